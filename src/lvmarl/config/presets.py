"""The paper's per-task hyperparameters (its appendix tables) as configuration values.

``preset(algo, env)`` returns the values that differ from ``TrainConfig``'s defaults (the MPE
settings); a key given explicitly always wins over a preset.

MaMuJoCo: the clip-HAPPO table serves every PPO-family algorithm (happo, mappo and ippo are
compared at clip-HAPPO's settings, as in the paper) and the clip-HATRPO table serves both TRPO
algorithms. The reference reuses the PPO clip as the value clip, and trains the critic with
the actor's learning rate, epochs and minibatches.

SMAX (``smax/<map>``, the stand-in for the paper's SMAC runs): the paper's common SMAC settings
for every map and every algorithm, and its per-map tables for clip-HAPPO and clip-HATRPO.
"""

from __future__ import annotations

# The paper's nine MaMuJoCo tasks, the one list of them (``envs/mamujoco.py`` builds exactly
# these fixed-robot configurations, ``config/experiments.py`` trains them), each with its rows of
# the paper's two tables:
#   clip-HAPPO, MLP 128x3: (lr_decay, lr, epochs, clip, minibatches, entropy_coef)
#   clip-HATRPO:           (critic_lr, critic_epochs, value_clip, kl_threshold)
MAMUJOCO_TASKS: dict[
    str, tuple[tuple[bool, float, int, float, int, float], tuple[float, int, float, float]]
] = {
    "Ant-4x2": ((False, 5e-4, 5, 0.1, 1, 0.0), (5e-4, 5, 0.2, 5e-3)),
    "Ant-8x1": ((False, 1e-3, 5, 0.1, 1, 0.0), (5e-4, 5, 0.2, 5e-3)),
    "HalfCheetah-2x3": ((False, 5e-4, 15, 0.05, 1, 0.01), (5e-4, 5, 0.2, 5e-3)),
    "HalfCheetah-6x1": ((False, 5e-4, 15, 0.05, 1, 0.01), (5e-4, 5, 0.2, 1e-2)),
    "Humanoid-17x1": ((True, 5e-4, 5, 0.1, 1, 0.0), (5e-4, 5, 0.2, 1e-2)),
    "Walker2d-3x2": ((True, 1e-3, 5, 0.05, 2, 0.0), (1e-3, 5, 0.2, 1e-2)),
    "Walker2d-6x1": ((False, 1e-3, 5, 0.05, 2, 0.0), (5e-4, 5, 0.2, 5e-3)),
    "ManySegmentSwimmer-10x2": ((False, 1e-4, 5, 0.15, 1, 1e-6), (1e-4, 5, 0.15, 1e-2)),
    "ManySegmentSwimmer-20x1": ((False, 1e-4, 5, 0.1, 1, 1e-5), (1e-4, 5, 0.15, 1e-2)),
}

# Common to every MaMuJoCo task (the paper's common table: 20 rollout threads, T = 200).
MAMUJOCO_COMMON: dict[str, object] = {
    "total_steps": 10_000_000,
    "n_envs": 20,
    "rollout_len": 200,
    "hidden": (128, 128, 128),
    "eval_episodes": 40,
    "eval_interval": 25,
}

TRPO_ALGOS = ("hatrpo", "clip_hatrpo")

# The paper's SMAC settings for every map: MLP 64x3, 20 environments of 160 steps, 1e7 steps,
# the FP state type (an agent-specific global state and a value per agent).
SMAX_COMMON: dict[str, object] = {
    "total_steps": 10_000_000,
    "n_envs": 20,
    "rollout_len": 160,
    "hidden": (64, 64, 64),
    "state": "FP",
}

# (algo, map) -> the paper's per-map choices (its SMAC tables for clip-HAPPO and clip-HATRPO).
SMAX_TUNED: dict[tuple[str, str], dict[str, object]] = {
    ("clip_happo", "27m_vs_30m"): {
        "ppo_epochs": 5,
        "critic_epochs": 5,
        "clip": 0.05,
        "gamma": 0.95,
    },
    ("clip_happo", "3s5z_vs_3s6z"): {
        "ppo_epochs": 5,
        "critic_epochs": 5,
        "clip": 0.2,
        "num_minibatches": 2,
        "critic_minibatches": 2,
        "gamma": 0.95,
    },
    ("clip_hatrpo", "27m_vs_30m"): {
        "critic_lr": 5e-4,
        "gamma": 0.99,
        "kl_threshold": 1e-3,
        "backtrack_coef": 0.8,
    },
    ("clip_hatrpo", "3s5z_vs_3s6z"): {
        "hidden": (128, 128, 128),
        "critic_lr": 5e-4,
        "gamma": 0.99,
        "kl_threshold": 5e-3,
        "backtrack_coef": 0.5,
    },
    # The paper ran these two maps with one actor shared by all agents (its parameter-sharing
    # comparison); until a shared sequential scheme exists they preset clip_happo itself.
    ("clip_happo", "6h_vs_8z"): {"lr": 1e-4, "critic_lr": 1e-4, "state": "FP"},
    ("clip_happo", "8m_vs_9m"): {
        "lr": 1e-4,
        "critic_lr": 1e-4,
        "state": "EP",
        "ppo_epochs": 10,
        "critic_epochs": 10,
        "clip": 0.1,
        "total_steps": 5_000_000,
    },
}

# Whether the paper's policy network for these presets was recurrent (a GRU after the MLP,
# chunks of 10 steps, the default chunk_length); ``smax`` applies it as ``recurrent``.
SMAX_RECURRENT: dict[tuple[str, str], bool] = {
    ("clip_happo", "27m_vs_30m"): True,
    ("clip_happo", "3s5z_vs_3s6z"): True,
    ("clip_hatrpo", "27m_vs_30m"): True,
    ("clip_hatrpo", "3s5z_vs_3s6z"): False,
    ("clip_happo", "6h_vs_8z"): False,
    ("clip_happo", "8m_vs_9m"): True,
}

# (algo or "*", env) -> values for tasks with one fixed preset.
FIXED: dict[tuple[str, str], dict[str, object]] = {
    ("clip_happo", "mpe/simple_reference"): {"ppo_epochs": 10},
}


def mamujoco(algo: str, task: str) -> dict[str, object]:
    """The paper's settings for ``mamujoco/<task>`` (a paper task) and ``algo``."""
    values: dict[str, object] = dict(MAMUJOCO_COMMON)
    if task.startswith("ManySegmentSwimmer"):
        values.update(hidden=(256, 256), max_grad_norm=5.0)
        if task.endswith("20x1"):
            values["total_steps"] = 20_000_000
    if algo in TRPO_ALGOS:
        critic_lr, critic_epochs, value_clip, kl = MAMUJOCO_TASKS[task][1]
        values.update(
            lr_decay=False,
            critic_lr=critic_lr,
            critic_epochs=critic_epochs,
            value_clip=value_clip,
            kl_threshold=kl,
        )
    else:
        lr_decay, lr, epochs, clip, minibatches, entropy = MAMUJOCO_TASKS[task][0]
        values.update(
            lr_decay=lr_decay,
            lr=lr,
            critic_lr=lr,
            ppo_epochs=epochs,
            critic_epochs=epochs,
            clip=clip,
            value_clip=clip,
            num_minibatches=minibatches,
            critic_minibatches=minibatches,
            entropy_coef=entropy,
        )
    return values


def smax(algo: str, map_name: str) -> dict[str, object]:
    """The paper's settings for ``smax/<map_name>`` and ``algo``."""
    values: dict[str, object] = {**SMAX_COMMON, **SMAX_TUNED.get((algo, map_name), {})}
    if SMAX_RECURRENT.get((algo, map_name), False):
        values["recurrent"] = True
    return values


def preset(algo: str, env: str) -> dict[str, object]:
    """Values of the paper's tables for ``algo`` on ``env`` (empty where it has none)."""
    values: dict[str, object] = {}
    family, _, task = env.partition("/")
    if family == "mamujoco" and task in MAMUJOCO_TASKS:
        values.update(mamujoco(algo, task))
    if family == "smax":
        values.update(smax(algo, task))
    values.update(FIXED.get(("*", env), {}))
    values.update(FIXED.get((algo, env), {}))
    return values
