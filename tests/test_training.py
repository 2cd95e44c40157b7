"""The training iteration and the run outputs, on MPE with tiny configurations.

Compilation dominates here (tens of seconds per program on two cores), so each distinct program
is built once: one full run through ``loop.train`` (two seeds) serves the output, determinism
and replay checks, and every other algorithm and task is smoke-tested by jitting
``TrainingProgram.iteration`` alone (no evaluation program). The replay and the second identical run
hit the session's compilation cache (tests/conftest.py).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from lvmarl import cli
from lvmarl.algorithms import ALGORITHMS
from lvmarl.algorithms.schemes import scheme_for
from lvmarl.algorithms.types import normalize_advantages
from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_task
from lvmarl.rollout.acting import Acting
from lvmarl.training.learner import Learner
from lvmarl.training.loop import train
from lvmarl.training.program import TrainingProgram

TINY = dict(n_envs=4, rollout_len=25, hidden=(16, 16), ppo_epochs=1, critic_epochs=1)
BASE_ALGO = "clip_happo"
# 4 iterations of 100 steps in chunks of 2, evaluated after iterations 2 and 4
BASE = dict(
    TINY,
    algo=BASE_ALGO,
    env="mpe/simple_spread",
    seeds=2,
    seed=3,
    total_steps=400,
    log_interval=2,
    eval_interval=2,
    eval_episodes=4,
    progress=False,
)
NUM_AGENTS = 3
REQUIRED_SUMMARY = (
    "algo",
    "env",
    "seeds",
    "env_steps",
    "wall_seconds",
    "compile_seconds",
    "sps",
    "final_eval_return",
    "final_eval_return_mean",
)
TIME_KEYS = ("wall_seconds", "compile_seconds", "sps", "total_wall_seconds", "segments")


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# the tests that read base_run run on one worker, which builds it once
ON_BASE_RUN_WORKER = pytest.mark.xdist_group("base_run")


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("base") / "run"
    config = build(TrainConfig, dict(BASE, out=str(out)))
    summary = train(config)
    return out, summary


# -- outputs --------------------------------------------------------------------------------


@ON_BASE_RUN_WORKER
def test_run_folder_holds_config_metrics_summary(base_run):
    out, summary = base_run
    assert sorted(p.name for p in out.iterdir()) == [
        "checkpoints",
        "config.yaml",
        "metrics.csv",
        "summary.json",
    ]
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["algo"] == BASE_ALGO and saved["seeds"] == 2 and saved["out"] == str(out)
    assert saved["hidden"] == [16, 16]
    # resolved values only: the same file replays the same way on any machine
    assert None not in saved.values(), saved
    assert saved["action_space"] == "continuous" and saved["episode_length"] == 25
    assert isinstance(saved["update_seed_batch"], int)
    assert json.loads((out / "summary.json").read_text()) == summary


@ON_BASE_RUN_WORKER
def test_metrics_columns(base_run):
    out, _ = base_run
    rows = read_rows(out / "metrics.csv")
    columns = set(rows[0])
    required = {"env_steps", "seed", "train_return", "eval_return"}
    required |= {f"adv_var_pos_{k}" for k in range(NUM_AGENTS)}
    assert required <= columns, sorted(required - columns)
    assert f"adv_var_pos_{NUM_AGENTS}" not in columns
    for row in rows:
        assert math.isfinite(float(row["train_return"]))
        for k in range(NUM_AGENTS):
            assert float(row[f"adv_var_pos_{k}"]) >= 0.0
        # position 0 trains with weight 1 on normalized advantages: variance ≈ 1
        assert float(row["adv_var_pos_0"]) == pytest.approx(1.0, abs=1e-3)
        # clip_happo: the weight min(M, 1) never exceeds 1
        for k in range(NUM_AGENTS):
            assert float(row[f"weight_max_pos_{k}"]) <= 1.0 + 1e-6
        assert sorted(int(row[f"order_pos_{k}"]) for k in range(NUM_AGENTS)) == [0, 1, 2]


@ON_BASE_RUN_WORKER
def test_rows_for_both_seeds_and_eval_only_where_evaluated(base_run):
    out, summary = base_run
    rows = read_rows(out / "metrics.csv")
    assert [(int(r["seed"]), int(r["iteration"])) for r in rows] == [
        (3, 1),
        (3, 2),
        (4, 1),
        (4, 2),
        (3, 3),
        (3, 4),
        (4, 3),
        (4, 4),
    ]
    for row in rows:
        assert int(row["env_steps"]) == 100 * int(row["iteration"])
        evaluated = int(row["iteration"]) in (2, 4)
        assert (row["eval_return"] != "") == evaluated, row
    final = {int(r["seed"]): float(r["eval_return"]) for r in rows if r["iteration"] == "4"}
    np.testing.assert_allclose([final[3], final[4]], summary["final_eval_return"], rtol=1e-6)
    # the two seeds are different runs
    by_seed = {s: [r["train_return"] for r in rows if int(r["seed"]) == s] for s in (3, 4)}
    assert by_seed[3] != by_seed[4]


@ON_BASE_RUN_WORKER
def test_summary_fields(base_run):
    _, summary = base_run
    for key in REQUIRED_SUMMARY:
        assert key in summary, key
    assert summary["algo"] == BASE_ALGO and summary["env"] == "mpe/simple_spread"
    assert summary["seeds"] == [3, 4]
    assert summary["env_steps"] == 400
    assert isinstance(summary["final_eval_return"], list) and len(summary["final_eval_return"]) == 2
    assert summary["final_eval_return_mean"] == pytest.approx(
        np.mean(summary["final_eval_return"]), rel=1e-6
    )
    assert summary["wall_seconds"] > 0 and summary["compile_seconds"] > 0 and summary["sps"] > 0
    assert [h["iteration"] for h in summary["eval_history"]] == [0, 2, 4]


# -- determinism and replay -----------------------------------------------------------------


def summary_without_times(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in TIME_KEYS and k != "checkpoint"}
    out["config"] = {k: v for k, v in summary["config"].items() if k != "out"}
    return out


@ON_BASE_RUN_WORKER
def test_same_seed_gives_identical_metrics(base_run, tmp_path):
    out, summary = base_run
    again = tmp_path / "again"
    second = train(build(TrainConfig, dict(BASE, out=str(again))))
    assert (again / "metrics.csv").read_text() == (out / "metrics.csv").read_text()
    assert summary_without_times(second) == summary_without_times(summary)


@ON_BASE_RUN_WORKER
def test_cli_replay_from_config_yaml(base_run, tmp_path, capsys):
    out, summary = base_run
    replay = tmp_path / "replay"
    code = cli.main(["train", f"config={out / 'config.yaml'}", f"out={replay}"])
    assert code == 0, capsys.readouterr().err
    assert (replay / "metrics.csv").read_text() == (out / "metrics.csv").read_text()
    first = yaml.safe_load((out / "config.yaml").read_text())
    second = yaml.safe_load((replay / "config.yaml").read_text())
    assert second.pop("out") == str(replay)
    first.pop("out")
    assert first == second
    replayed = json.loads((replay / "summary.json").read_text())
    assert replayed["final_eval_return"] == summary["final_eval_return"]
    assert "results:" in capsys.readouterr().out


def test_a_seed_trained_with_others_has_the_numbers_it_has_alone():
    """No seed's training reads another's: seed 2 of seeds 0-3 ends two iterations where seed 2
    trained alone does, every state and metric equal to float rounding (on a CPU each seed's
    iteration runs in turn, and the default build gave the same bits; at the tests' LLVM
    optimization level 0 the last digits can differ)."""
    values = dict(TINY, hidden=(128, 128), algo=BASE_ALGO, env="mpe/simple_spread", total_steps=200)
    runs = {}
    for first, seeds in ((0, 4), (2, 1)):
        config = build(TrainConfig, dict(values, seed=first, seeds=seeds))
        learner = Learner(config, make_task(config))
        keys = jax.numpy.stack([jax.random.PRNGKey(first + s) for s in range(seeds)])
        program = TrainingProgram(learner)
        run = jax.jit(lambda s, r, program=program: program.run_chunk(s, r, 2))
        rollouts = program.acting.init_rollout_seeds(keys)
        states, _, metrics = run(learner.init_seeds(keys), rollouts)
        runs[seeds] = jax.tree.map(np.asarray, (states, metrics))
    together = jax.tree.map(lambda x: x[2], runs[4])
    alone = jax.tree.map(lambda x: x[0], runs[1])
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731
    jax.tree.map(close, together, alone)


# -- every algorithm, one compiled iteration at a time --------------------------------------


def iterate(values: dict, count: int = 2):
    """Jit ``TrainingProgram.iteration`` for one seed and run it ``count`` times; returns the
    learner states, the metrics and the last rollout state."""
    config = build(TrainConfig, dict(TINY, total_steps=100 * count, progress=False, **values))
    task = make_task(config)
    learner = Learner(config, task)
    key = jax.random.PRNGKey(0)
    states = [jax.jit(learner.init)(key)]
    program = TrainingProgram(learner)
    rollout_state = jax.jit(program.acting.init_rollout)(key)
    step = jax.jit(program.iteration)
    metrics = []
    for _ in range(count):
        state, rollout_state, m = step(states[-1], rollout_state)
        states.append(state)
        metrics.append(jax.device_get(m))
    return task, learner, jax.device_get(states), metrics, jax.device_get(rollout_state)


def changed(before, after) -> bool:
    return any(
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True)
    )


def check_iteration(task, learner, states, metrics):
    """What every algorithm's iteration must satisfy."""
    n = task.num_agents
    scheme = scheme_for(learner.spec)
    for i, m in enumerate(metrics):
        for path, value in jax.tree_util.tree_flatten_with_path(m)[0]:
            assert np.all(np.isfinite(value)), (
                f"iteration {i}: {jax.tree_util.keystr(path)} = {value}"
            )
        assert int(m.scalars["env_steps"]) == 100 * (i + 1)
        # rollout_len 25 = the episode length: each of the 4 envs ends one episode
        assert float(m.scalars["episodes"]) == 4.0
        assert {"policy_loss", "entropy", "approx_kl", "grad_norm"} <= set(m.by_agent)
        if scheme == "coordinated":
            # CoPPO moves every agent at once, weighed by the others' ratios: no update order
            assert m.by_position == {}
            assert m.by_agent["adv_variance"].shape == (n,)
            continue
        assert sorted(m.by_position["order"].tolist()) == list(range(n))
        assert m.by_position["adv_variance"].shape == (n,)
        if scheme == "simultaneous":  # no previous agents, so no weight or factor
            assert not {"weight_mean", "weight_max", "factor_mean", "factor_max"} & set(
                m.by_position
            )
        else:
            assert m.by_position["weight_mean"][0] == 1.0 and m.by_position["factor_mean"][0] == 1.0
    for before, after in zip(states[:-1], states[1:], strict=True):
        for p in range(learner.num_actor_sets):
            old, new = (jax.tree.map(lambda x, p=p: x[p], s.actor_params) for s in (before, after))
            assert changed(old, new), f"actor set {p} did not move"
        assert changed(before.critic_params, after.critic_params)
    assert np.all(states[-1].value_norm.debiasing_term > 0)


SMOKE_ALGOS = [name for name in ALGORITHMS if name != BASE_ALGO]  # BASE_ALGO: by base_run
# clip_hatrpo is hatrpo's step with base_run's clipped weight: with -m slow only
SLOW_SMOKE = ("clip_hatrpo",)


@pytest.mark.parametrize(
    "algo",
    [pytest.param(a, marks=pytest.mark.slow if a in SLOW_SMOKE else ()) for a in SMOKE_ALGOS],
)
def test_algorithm_iteration_on_simple_spread(algo):
    spec = ALGORITHMS[algo]
    task, learner, states, metrics, rollout_state = iterate(
        dict(algo=algo, env="mpe/simple_spread")
    )
    check_iteration(task, learner, states, metrics)
    n = task.num_agents
    leading = {x.shape[0] for x in jax.tree.leaves(states[0].actor_params)}
    assert leading == {1 if spec.share_actor else n}
    critics = {x.shape[0] for x in jax.tree.leaves(states[0].critic_params)}
    assert critics == {n if spec.critic == "local" else 1}
    for m in metrics:
        positions = m.by_position
        if spec.weight == "others_clipped":
            # CoPPO: clip(Π_{i≠m} r_i, 1 ± ε₂) for every agent, all of them at once
            eps = learner.config.coppo_clip_others
            agents = m.by_agent
            assert "order" not in positions
            assert np.all(agents["weight_max"] <= 1.0 + eps + 1e-6)
            assert np.all(agents["weight_mean"] >= 1.0 - eps - 1e-6)
            assert np.all(agents["factor_max"] >= agents["weight_max"] - 1e-6)
            continue
        if spec.update == "simultaneous":
            assert "weight_max" not in positions  # weight 1: nothing to report
            np.testing.assert_array_equal(positions["order"], np.arange(n))
        elif spec.weight == "raw":
            np.testing.assert_allclose(positions["weight_max"], positions["factor_max"], rtol=1e-6)
        else:
            assert np.all(positions["weight_max"] <= 1.0)
        assert positions["adv_variance"][0] == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize(
    "algo", ["clip_happo", pytest.param("clip_hatrpo", marks=pytest.mark.slow)]
)
def test_sequential_family_with_a_shared_actor(algo):
    """share_actor=true: one actor set trained by the interleaved scheme; metrics stay by position
    (position 0 has weight 1 and variance ≈ 1) and the clipped weight stays at most 1."""
    task, learner, states, metrics, _ = iterate(dict(algo=algo, share_actor=True, ppo_epochs=2))
    check_iteration(task, learner, states, metrics)
    assert {x.shape[0] for x in jax.tree.leaves(states[0].actor_params)} == {1}
    for m in metrics:
        assert np.all(m.by_position["weight_max"] <= 1.0)
        assert m.by_position["adv_variance"][0] == pytest.approx(1.0, abs=1e-3)


def test_fixed_order_keeps_positions():
    """fixed_order=true: order_pos_k is k at every iteration, so each position's metrics are
    those of agent k."""
    task, learner, states, metrics, _ = iterate(dict(algo="happo", fixed_order=True), count=3)
    check_iteration(task, learner, states, metrics)
    for m in metrics:
        np.testing.assert_array_equal(m.by_position["order"], np.arange(task.num_agents))
        # position 0 is agent 0, trained with weight 1
        assert m.by_position["adv_variance"][0] == pytest.approx(1.0, abs=1e-3)


# clip_happo on the TINY problem with 2 epochs × 2 minibatches, recorded from the code before the
# update schemes took over the epoch and minibatch loops (commit 98b4c8e, whose learner and
# rollout states already had their own key streams): (iteration, metric) -> float32 values.
RECORDED_CLIP_HAPPO = {
    (0, "train_return"): [-49.069091796875],
    (0, "critic_loss"): [0.6906378865242004],
    (0, "policy_loss_agent"): [-0.019092142581939697, -0.006384205538779497, -0.03204129636287689],
    (0, "adv_variance_pos"): [0.9983950853347778, 0.9633374214172363, 0.9223488569259644],
    (0, "factor_max_pos"): [1.0, 1.1735624074935913, 1.3630053997039795],
    (1, "train_return"): [-77.69248962402344],
    (1, "critic_loss"): [1.369572401046753],
    (1, "policy_loss_agent"): [-0.010102344676852226, -0.0022919392213225365, -0.01431412436068058],
    (1, "adv_variance_pos"): [0.9755566716194153, 0.9405276775360107, 0.940625786781311],
    (1, "factor_max_pos"): [1.0, 1.105493426322937, 1.2028931379318237],
}
# where each recorded metric is in the iteration's ``UpdateMetrics``
RECORDED_FIELDS = {
    "train_return": ("scalars", "train_return"),
    "critic_loss": ("scalars", "critic_loss"),
    "policy_loss_agent": ("by_agent", "policy_loss"),
    "adv_variance_pos": ("by_position", "adv_variance"),
    "factor_max_pos": ("by_position", "factor_max"),
}


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="numbers recorded on the CPU backend")
def test_clip_happo_matches_recorded_numbers():
    """With its default keys (weight_clip=1, independent actors) clip_happo gives the numbers
    recorded from the code before the update schemes took over the epoch and minibatch loops.

    Within float32 rounding, not bit for bit: XLA's CPU code generation depends on the
    processor's instruction set (AVX2 or AVX-512 kernels sum in different orders), and on an
    AVX2-only machine these numbers differ from the recording in the 6th significant digit
    (at most 5.5e-5 relative, on a policy loss of 0.002). Any change to the algorithm, its keys
    or its sample order moves them by far more. Bit identity on one machine is asserted by
    ``test_same_seed_gives_identical_metrics``."""
    _, _, _, metrics, _ = iterate(dict(algo="clip_happo", ppo_epochs=2, num_minibatches=2))
    for (iteration, name), values in RECORDED_CLIP_HAPPO.items():
        group, field = RECORDED_FIELDS[name]
        got = np.atleast_1d(np.asarray(getattr(metrics[iteration], group)[field]))
        np.testing.assert_allclose(
            got, np.float32(values), rtol=2e-4, atol=1e-6, err_msg=f"{iteration} {name}"
        )


@pytest.mark.slow  # the discrete test below pads the same observations
def test_speaker_listener_continuous_pads_observations_and_actions():
    task, learner, states, metrics, rollout_state = iterate(
        dict(algo="happo", env="mpe/simple_speaker_listener")
    )
    check_iteration(task, learner, states, metrics)
    assert task.agent_action_sizes == (3, 5) and task.agent_obs_dims == (3, 11)
    assert task.action_dim == 5 and task.obs_dim == 11
    # In the first iteration (one epoch, one minibatch) the entropy is measured before any
    # update, at σ = 0.5·sigmoid(1) in every real dimension: padded dimensions must not count.
    sigma = 0.5 / (1.0 + np.exp(-1.0))
    per_dim = 0.5 + 0.5 * np.log(2 * np.pi) + np.log(sigma)
    np.testing.assert_allclose(
        metrics[0].by_agent["entropy"], [3 * per_dim, 5 * per_dim], rtol=1e-5
    )


def test_speaker_listener_discrete_masks_padded_actions():
    task, learner, states, metrics, rollout_state = iterate(
        dict(algo="mappo", env="mpe/simple_speaker_listener", action_space="discrete")
    )
    check_iteration(task, learner, states, metrics)
    assert task.discrete and task.agent_action_sizes == (3, 5)
    # Near-uniform initial policies (head gain 0.01) over each agent's own actions: the speaker's
    # two padded actions are unavailable, so its entropy is log 3, not log 5. The shared actor's
    # metrics pool both agents, so both report the pooled mean (log 3 + log 5) / 2.
    np.testing.assert_allclose(
        metrics[0].by_agent["entropy"], (np.log(3) + np.log(5)) / 2, rtol=1e-3
    )
    dist = learner.policy(
        jax.tree.map(lambda x: x[0], states[-1].actor_params),
        rollout_state.observation.obs[:, 0],
        rollout_state.observation.action_mask[:, 0],
    )
    probs = np.asarray(dist.probs())
    assert np.all(probs[:, 3:] == 0.0)  # the speaker never picks a padded action
    np.testing.assert_allclose(
        np.asarray(dist.entropy()), np.log(3), rtol=2e-2
    )  # after two small updates


def test_learner_builds_every_registered_algorithm():
    """Every registered algorithm has a spec the Learner can wire (no compilation)."""
    task = make_task(build(TrainConfig, dict(TINY, total_steps=100)))
    for name in ALGORITHMS:
        learner = Learner(build(TrainConfig, dict(TINY, algo=name, total_steps=100)), task)
        assert learner.num_actor_sets == (1 if ALGORITHMS[name].share_actor else 3)
        for share in (True, False):  # every algorithm with and without a shared actor
            values = dict(TINY, algo=name, total_steps=100, share_actor=share)
            learner = Learner(build(TrainConfig, values), task)
            assert learner.num_actor_sets == (1 if share else 3)


def test_fp_state_one_critic_valued_per_agent():
    """state=FP: one centralized critic (one parameter set, one ValueNorm) valued on each
    agent's own global state, a value channel per agent, and the advantages normalized once
    over all agents' samples, not per agent."""
    config = build(
        TrainConfig,
        dict(TINY, algo=BASE_ALGO, env="mpe/simple_spread", state="FP", total_steps=200),
    )
    task = make_task(config)
    learner = Learner(config, task)
    n = task.num_agents
    assert learner.value_channels == n and learner.num_critics == 1
    assert learner.critic_input_dim == task.state_dim + n + task.obs_dim
    key = jax.random.PRNGKey(0)
    states = [jax.jit(learner.init)(key)]
    acting = Acting(learner)
    rollout_state = jax.jit(acting.init_rollout)(key)
    rollout, update = jax.jit(acting.rollout), jax.jit(learner.update)
    metrics = []
    for _ in range(2):
        rollout_state, trajectory = rollout(states[-1], rollout_state)
        state, m = update(states[-1], trajectory)
        # By hand: the first agent's normalized advantages, normalized over every agent.
        _, values, advantages, _ = learner.advantages(states[-1], trajectory)
        assert values.shape == (config.rollout_len, config.n_envs, n)
        pooled = normalize_advantages(advantages, trajectory.observation.active)
        first = int(m.by_position["order"][0])
        expected = float(np.var(np.asarray(pooled[..., first])))
        assert abs(expected - 1.0) > 1e-3  # per-agent normalization would give 1
        assert float(m.by_position["adv_variance"][0]) == pytest.approx(expected, rel=1e-3)
        states.append(state)
        metrics.append(jax.device_get(m))
    check_iteration(task, learner, jax.device_get(states), metrics)
    assert {x.shape[0] for x in jax.tree.leaves(states[-1].critic_params)} == {1}
    assert states[-1].value_norm.running_mean.shape == (1,)
    _, values = learner._values(states[-1], rollout_state.observation)
    assert values.shape == (config.n_envs, n)
    assert np.all(np.std(np.asarray(values), axis=-1) > 0)  # agent-specific values


def test_one_chunk_program_serves_shorter_chunks():
    """``TrainingProgram.compile_chunks``: the program of up to 3 iterations, asked for 2, ends
    where the program of exactly 2 iterations ends, every state and metric the same bits, and
    its metrics past the count are zeros."""
    config = build(TrainConfig, dict(TINY, algo=BASE_ALGO, env="mpe/simple_spread", seeds=2))
    learner = Learner(config, make_task(config))
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(2)])
    program = TrainingProgram(learner)
    states, rollouts = learner.init_seeds(keys), program.acting.init_rollout_seeds(keys)
    exact = program.compile_chunk(states, rollouts, 2)(states, rollouts)
    upto = program.compile_chunks(states, rollouts, 3)(states, rollouts, np.int32(2))
    exact, upto = jax.device_get(exact), jax.device_get(upto)
    jax.tree.map(np.testing.assert_array_equal, exact[:2], upto[:2])
    trimmed = jax.tree.map(lambda m: m[:, :2], upto[2])
    jax.tree.map(np.testing.assert_array_equal, exact[2], trimmed)
    for leaf in jax.tree.leaves(upto[2]):
        assert not np.any(leaf[:, 2:])
