"""The training configuration: every key of ``lvmarl train``, with its default and its check.

``make_config`` builds one; the command line, ``train()`` from Python and a replayed
``config.yaml`` all go through it, so the same keys give the same configuration. Defaults are the
paper's MPE settings (``docs/algorithms.md``, "Defaults and presets"). ``config/presets.py`` holds
the per-task values of the paper's tables; they apply to every key that is not given explicitly. A
built configuration holds resolved values only: the task's action space and episode length, and
an ``update_seed_batch`` and an ``overlap`` chosen for this machine when not given, so that its
``config.yaml`` replays the same way on any machine.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

from lvmarl.algorithms.registry import ALGORITHMS, AlgorithmSpec
from lvmarl.config.engine import ConfigError, build, field

# CoPPO's ε₂ (docs/algorithms.md says where it comes from)
COPPO_CLIP_OTHERS = 0.1
# Keys that change neither a run's numbers nor its state and that each machine chooses for
# itself unless given: where they were not given, two runs that differ in them are the same.
MACHINE_CHOSEN_KEYS = ("update_seed_batch", "overlap")
# overlap's default on a CPU: the actors and the critics train at once when an update step's
# samples times its widest layer are at most this; above it XLA's products use both cores
# already, and two programs at once ran no faster (docs/performance.md, "The actors and the
# critics at once")
OVERLAP_MAX_PRODUCT = 1 << 18


def _algorithms() -> tuple[str, ...]:
    return tuple(ALGORITHMS)


@dataclass(frozen=True)
class TrainConfig:
    """Every key of ``lvmarl train``. Build one with ``make_config``, which applies the presets
    and checks every value; the constructor takes the values exactly as given."""

    algo: str = field("clip_happo", "algorithm", choices=_algorithms)
    env: str = field("mpe/simple_spread", "environment (see lvmarl list)")
    action_space: Literal["default", "continuous", "discrete"] = field(
        "default", "action space kind (default: the task's own; continuous for MPE)"
    )
    obs_mode: Literal["default", "full", "local"] = field(
        "default",
        "what each agent observes (MaMuJoCo: full = the paper's, local = k-hop neighbourhood)",
    )
    obsk: int = field(1, "neighbourhood depth k of obs_mode=local", min=0)
    state: Literal["EP", "FP"] = field(
        "EP",
        "centralized critic input: EP one global state, one value; FP each agent's own global "
        "state (global state, agent id, own features), a value per agent (local critics: unused)",
    )
    seeds: int = field(1, "number of seeds trained in one process (vmapped)", min=1)
    seed: int = field(0, "first seed; seeds are seed, seed+1, ...", min=0)
    total_steps: int = field(2_000_000, "environment steps per seed", min=1)
    n_envs: int = field(20, "parallel rollout environments per seed", min=1)
    rollout_len: int = field(200, "steps per environment per iteration", min=1)
    episode_length: int | None = field(
        None, "time limit of an episode, a truncation (default: the task's own, 25 for MPE)", min=1
    )
    hidden: tuple[int, ...] = field((128, 128), "hidden layer widths of actor and critic", min=1)
    feature_norm: bool = field(True, "LayerNorm on the network inputs")
    recurrent: bool = field(
        False,
        "a GRU (of the last hidden width) after the MLP of actors and critics, trained on "
        "chunks of chunk_length steps",
    )
    chunk_length: int = field(
        10, "steps per training chunk of recurrent networks; must divide rollout_len", min=1
    )
    lr: float = field(5e-4, "actor learning rate", gt=0.0)
    critic_lr: float = field(5e-4, "critic learning rate", gt=0.0)
    adam_eps: float = field(1e-5, "Adam epsilon", gt=0.0)
    lr_decay: bool = field(False, "decay both learning rates linearly to 0")
    ppo_epochs: int = field(5, "actor epochs per iteration (PPO)", min=1)
    num_minibatches: int = field(1, "actor minibatches per epoch (PPO)", min=1)
    critic_epochs: int = field(5, "critic epochs per iteration", min=1)
    critic_minibatches: int = field(1, "critic minibatches per epoch", min=1)
    clip: float = field(0.2, "PPO ratio clip ε", gt=0.0, max=1.0)
    value_clip: float = field(0.2, "value clip (the reference reuses the PPO ε)", gt=0.0)
    use_clipped_value_loss: bool = field(True, "max of plain and clipped value loss")
    huber_delta: float = field(10.0, "Huber δ of the value loss", gt=0.0)
    value_loss_coef: float = field(1.0, "value loss coefficient", gt=0.0)
    entropy_coef: float = field(0.01, "entropy bonus coefficient", min=0.0)
    max_grad_norm: float = field(10.0, "global grad-norm clip", gt=0.0)
    gamma: float = field(0.99, "discount", min=0.0, max=1.0)
    gae_lambda: float = field(0.95, "GAE λ", min=0.0, max=1.0)
    use_value_norm: bool = field(True, "normalize value targets (ValueNorm)")
    truncation: Literal["bootstrap", "zero"] = field(
        "bootstrap", "at a time limit: bootstrap from the final state, or the reference's zero"
    )
    fixed_order: bool = field(False, "sequential update in agent order 0..N-1 every iteration")
    share_actor: bool | None = field(
        None,
        "one actor network for all agents (default: the algorithm's own, true for mappo and "
        "coppo); with a sequential update the agents' steps interleave with the epochs",
    )
    weight_clip: tuple[float, ...] = field(
        (1.0,),
        "threshold c of the clipped weight min(M, c) (clip_happo, clip_hatrpo); a list such as "
        "1,1.5,2 gives c by update position, the last repeating for later positions",
        gt=0.0,
    )
    coppo_clip_others: float = field(
        COPPO_CLIP_OTHERS,
        "CoPPO's ε₂: clip of the other agents' ratio product to [1-ε₂, 1+ε₂]",
        gt=0.0,
        max=1.0,
    )
    kl_threshold: float = field(0.005, "TRPO KL threshold δ", gt=0.0)
    cg_iters: int = field(10, "TRPO conjugate-gradient iterations", min=1)
    cg_damping: float = field(0.1, "TRPO Fisher damping", min=0.0)
    ls_steps: int = field(10, "TRPO line-search steps", min=1)
    backtrack_coef: float = field(0.8, "TRPO line-search backtracking coefficient", gt=0.0, max=1.0)
    accept_ratio: float = field(0.5, "TRPO accepted improvement ratio", min=0.0)
    trpo_kl: Literal["true", "reference"] = field(
        "true", "categorical KL in TRPO: true KL, or the reference's approximation"
    )
    update_seed_batch: int | None = field(
        None,
        "seeds trained side by side (vmap) per step of a compiled loop (a JAX task's rollout "
        "and update, a host task's update); 0: all at once; default: 1 on CPU (batched "
        "matmuls are slow there), 0 on accelerators, stored as the number chosen",
        min=0,
    )
    overlap: bool | None = field(
        None,
        "train the critics on a second thread while the actors train (an iteration is then "
        "three compiled programs, its rollout's, its actors' and its critics', instead of one "
        "program for a chunk of iterations); the same numbers with MLP networks, recurrent "
        "ones round differently in float32's last bits; default: true on a CPU for MLP "
        "networks whose update's products are small (samples per minibatch times the widest "
        f"layer at most {OVERLAP_MAX_PRODUCT:,}; larger ones keep both cores busy already), "
        "false otherwise, for recurrent networks and on accelerators; stored as chosen",
    )
    env_workers: int = field(
        0,
        "worker processes stepping host environments (MuJoCo, PettingZoo); 0: this process",
        min=0,
    )
    compile_cache: str = field(
        "default",
        "persistent compilation cache, and the traced programs of lvmarl train: default (a "
        "user cache folder), off, or a folder",
    )
    eval_interval: int = field(
        25, "evaluate every this many iterations (0: only at the end)", min=0
    )
    eval_episodes: int = field(32, "episodes per evaluation (deterministic actions)", min=1)
    log_interval: int = field(5, "iterations per compiled chunk between host updates", min=1)
    checkpoint_interval: int = field(
        50,
        "write a checkpoint after the chunk that reaches every this many iterations "
        "(0: only at the end and on an interrupt)",
        min=0,
    )
    keep_checkpoints: int = field(2, "how many checkpoints to keep (the newest)", min=1)
    progress: bool = field(True, "show a progress bar")
    logger: tuple[str, ...] = field(
        ("csv",),
        "where metrics go besides metrics.csv (always written): csv, tensorboard, wandb "
        "(offline), as a list such as csv,tensorboard",
    )
    out: str = field("", "output folder (default runs/<env>/<algo>/<timestamp>)")

    def __post_init__(self) -> None:
        # Resolved here, so that no configuration (nor its config.yaml) holds a None that
        # another machine would resolve differently.
        if self.update_seed_batch is None or self.overlap is None:
            from lvmarl.algorithms.batching import default_batch, on_cpu

            if self.update_seed_batch is None:
                object.__setattr__(self, "update_seed_batch", default_batch())
            if self.overlap is None:
                # never by default where it would change the numbers (recurrent networks)
                overlap = on_cpu() and not self.recurrent and self._small_products()
                object.__setattr__(self, "overlap", overlap)
        if self.share_actor is None and self.algo in ALGORITHMS:
            object.__setattr__(self, "share_actor", ALGORITHMS[self.algo].share_actor)

    @classmethod
    def presets(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """The preset of the (algo, env) that ``values`` name (the defaults where they do not).
        ``lvmarl.config.engine.build`` applies it to the keys that ``values`` does not give."""
        fields = cls.__dataclass_fields__
        algo = str(values.get("algo", fields["algo"].default))
        env = str(values.get("env", fields["env"].default))
        return preset_for(algo, env)

    def _small_products(self) -> bool:
        """Whether the update's largest minibatch times its widest layer is at most
        ``OVERLAP_MAX_PRODUCT`` (the default of ``overlap``)."""
        samples = self.n_envs * self.rollout_len
        minibatch = samples // max(1, min(self.num_minibatches, self.critic_minibatches))
        return minibatch * max(self.hidden) <= OVERLAP_MAX_PRODUCT

    @property
    def batch_size(self) -> int:
        return self.n_envs * self.rollout_len

    @property
    def samples(self) -> int:
        """Training samples per agent and iteration: steps, or chunks of chunk_length steps
        with recurrent networks."""
        if self.recurrent:
            return self.batch_size // self.chunk_length
        return self.batch_size

    @property
    def iterations(self) -> int:
        return self.total_steps // self.batch_size

    @property
    def spec(self) -> AlgorithmSpec:
        """The algorithm's row, with ``share_actor`` applied when given."""
        spec = ALGORITHMS[self.algo]
        if self.share_actor is not None:
            spec = replace(spec, share_actor=self.share_actor)
        return spec

    def weight_clips(self, num_agents: int) -> tuple[float, ...]:
        """c of the clipped weight min(M, c) at each of the ``num_agents`` update positions."""
        clips = self.weight_clip
        return tuple(clips[min(k, len(clips) - 1)] for k in range(num_agents))

    def validate(self) -> None:
        from lvmarl.algorithms.schemes import scheme_for
        from lvmarl.envs.registry import available, is_known
        from lvmarl.logging.loggers import check_loggers

        # before any folder exists: an unknown logger or a missing package is refused here
        check_loggers(self.logger)
        spec = self.spec
        scheme_for(spec)  # a combination no update scheme implements is refused here
        if spec.weight != "clipped" and self.weight_clip != (1.0,):
            raise ValueError(
                "weight_clip sets c of the clipped weight min(M, c) (clip_happo, clip_hatrpo); "
                f"algo {self.algo} has weight {spec.weight}"
            )
        if spec.weight != "others_clipped" and self.coppo_clip_others != COPPO_CLIP_OTHERS:
            raise ValueError(f"coppo_clip_others applies to coppo only, not to algo {self.algo}")
        if spec.update != "sequential" and self.fixed_order:
            raise ValueError(
                f"fixed_order applies to sequential updates; algo {self.algo} updates every "
                "agent at once"
            )
        if not is_known(self.env):
            raise ValueError(f"unknown env {self.env!r}; valid choices: {', '.join(available())}")
        if self.total_steps < self.batch_size:
            raise ValueError(
                f"total_steps must be at least n_envs*rollout_len = {self.batch_size}, "
                f"got {self.total_steps}"
            )
        if self.recurrent and self.rollout_len % self.chunk_length:
            raise ValueError(
                f"chunk_length must divide rollout_len = {self.rollout_len}, "
                f"got {self.chunk_length}"
            )
        for key, count in (
            ("num_minibatches", self.num_minibatches),
            ("critic_minibatches", self.critic_minibatches),
        ):
            if self.recurrent and self.samples % count:
                # recurrent minibatches are made of whole chunks
                raise ValueError(
                    f"{key} must divide the number of chunks "
                    f"n_envs*rollout_len/chunk_length = {self.samples}, got {count}"
                )
            if self.batch_size % count:
                raise ValueError(
                    f"{key} must divide n_envs*rollout_len = {self.batch_size}, got {count}"
                )


def preset_for(algo: str, env: str) -> dict[str, object]:
    """The paper's per-task values for ``algo`` on ``env`` (``config/presets.py``)."""
    from lvmarl.config.presets import preset

    return preset(algo, env)


def task_options(config: TrainConfig) -> dict[str, Any]:
    """The options the task factory gets (``envs.make(config.env, **options)``)."""
    options: dict[str, Any] = dict(
        action_space=config.action_space, episode_length=config.episode_length
    )
    if config.obs_mode != "default" or config.obsk != 1:
        options.update(obs_mode=config.obs_mode, obsk=config.obsk)
    return options


def make_config(values: Mapping[str, Any] | None = None, /, **keys: Any) -> TrainConfig:
    """The checked, resolved configuration for ``values`` and ``keys`` (``keys`` win): strings as
    on the command line or typed values. Every key not given takes the preset of its (algo, env),
    then the default; the task's own action space and episode length are written in. A replayed
    ``config.yaml`` gives every key, so no preset overrides it.

    ``make_config(algo="clip_happo", env="mpe/simple_reference")`` has ``ppo_epochs=10``, as
    ``lvmarl train algo=clip_happo env=mpe/simple_reference`` does. Raises ``ConfigError``.
    """
    return make_config_and_task(values, **keys)[0]


def make_task(config: TrainConfig) -> Any:
    """The configured task (a ``Task``); bad task options raise ValueError."""
    from lvmarl.envs import make  # it imports JAX

    return make(config.env, **task_options(config))


def make_config_and_task(
    values: Mapping[str, Any] | None = None, /, **keys: Any
) -> tuple[TrainConfig, Any]:
    """``make_config``, and the task it was checked against (built once, not again for the
    run)."""
    config = build(TrainConfig, {**(values or {}), **keys})
    try:
        task = make_task(config)  # after the keys are checked: it imports JAX
    except ConfigError:
        raise
    except ValueError as error:  # a bad task option, such as env=majority/3
        raise ConfigError(str(error)) from None
    return with_task(config, task), task


def with_task(config: TrainConfig, task: Any) -> TrainConfig:
    """``config`` with the task's own values in place of ``action_space=default`` and
    ``episode_length=None`` (a ``Task``: ``discrete``, ``episode_length``)."""
    action_space = "discrete" if task.discrete else "continuous"
    return replace(config, action_space=action_space, episode_length=task.episode_length)
