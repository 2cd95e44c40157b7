"""The host loop of ``lvmarl train``: compile, run chunks of iterations for all seeds at once,
evaluate, write the run folder, checkpoint, and resume.

Two backends feed the same loop. For a JAX task a chunk is one compiled program (rollout and
update, ``iterations`` times); for a host task each iteration steps the environments from
Python (``training/host.py``) and then calls the same update, compiled on its own.

After every chunk the loop checks each seed's losses, gradient norms and learner state; a seed
with a non-finite one is stopped: it keeps its state from before the chunk (its last good one),
gets no more metrics rows, and the other seeds go on unchanged (seeds never mix inside the
compiled programs, so their numbers are those of a run where nothing happened). Checkpoints
(``training/checkpoint.py``) are written at chunk ends every ``checkpoint_interval``
iterations, at the end, and when SIGINT or SIGTERM asks the run to stop; ``prepare_resume``
and ``train(..., resume=...)`` continue a run from one (docs/checkpoints.md).
"""

from __future__ import annotations

import datetime as _dt
import math
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from lvmarl import __version__
from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.config import ConfigError, build, load_yaml, save_yaml, to_dict
from lvmarl.envs import Task, make
from lvmarl.envs.host import is_host
from lvmarl.envs.snapshot import EnvStateError
from lvmarl.logging.loggers import Loggers
from lvmarl.logging.metrics import (
    MetricsWriter,
    column_name,
    flatten_iteration,
    logger_tags,
    metrics_prefix_ok,
    write_json,
)
from lvmarl.logging.progress import Progress
from lvmarl.training import compile_cache, program_store
from lvmarl.training.checkpoint import CheckpointError, Checkpoints, config_digest
from lvmarl.training.config import TrainConfig, make_config, task_options, with_task
from lvmarl.training.host import HostEvaluator, HostRollout
from lvmarl.training.learner import Learner, eval_outcome_metrics

# Metrics whose non-finite value stops a seed: losses and gradient norms (by agent, or a scalar),
# in the order a message names them when several turn non-finite in the same iteration.
CHECKED_METRICS = (("policy_loss", "agent"), ("grad_norm", "agent"), ("critic_loss", None))
EVAL_KEY_OFFSET = 1_000_003


def default_out_dir(config: TrainConfig) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("runs") / config.env / config.algo / stamp


def prepare_out_dir(config: TrainConfig) -> tuple[TrainConfig, Path]:
    """Resolve the output folder; refuse one that already holds a run (nothing is overwritten)."""
    out = Path(config.out) if config.out else default_out_dir(config)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out {str(out)!r} is a file, not a folder; choose another out=")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"out folder {str(out)!r} is not empty; choose another out=")
    return replace(config, out=str(out)), out


def _chunks(iterations: int, size: int) -> list[int]:
    sizes = [size] * (iterations // size)
    if iterations % size:
        sizes.append(iterations % size)
    return sizes


def _next_multiple(iteration: int, interval: int) -> float:
    """The first multiple of ``interval`` after ``iteration`` (never, for interval 0)."""
    return math.inf if interval == 0 else (iteration // interval + 1) * interval


def make_task(config: TrainConfig) -> Task:
    """The configured task; bad task options raise ValueError."""
    return make(config.env, **task_options(config))


def seed_ids(config: TrainConfig) -> list[int]:
    return [config.seed + i for i in range(config.seeds)]


def seed_keys(config: TrainConfig) -> jax.Array:
    """The PRNG keys [S, 2] every seed's learner and rollout states start from."""
    return jax.numpy.stack([jax.random.PRNGKey(s) for s in seed_ids(config)])


def eval_base_key(config: TrainConfig) -> jax.Array:
    """The key every evaluation of the run is drawn from (with its evaluation index)."""
    return jax.random.PRNGKey(config.seed + EVAL_KEY_OFFSET)


def eval_keys(config: TrainConfig, index: int) -> jax.Array:
    """The keys [S, 2] of evaluation ``index`` (the iteration it follows; 0 before training)."""
    return jax.random.split(jax.random.fold_in(eval_base_key(config), index), config.seeds)


def mean_returns(returns: np.ndarray) -> np.ndarray:
    """[S, K] episode returns -> [S] means (float64 sums, float32 results)."""
    return np.asarray(returns, np.float64).mean(axis=1).astype(np.float32)


def _seed_finite(tree: Any) -> np.ndarray:
    """[S] bool: every floating-point leaf of a stacked state tree is finite, per seed."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]
    seeds = leaves[0].shape[0]
    ok = np.ones((seeds,), bool)
    for leaf in leaves:
        if np.issubdtype(leaf.dtype, np.floating):
            ok &= np.isfinite(leaf.reshape(seeds, -1)).all(axis=1)
    return ok


def _hold(stopped: np.ndarray, new: Any, old: Any) -> Any:
    """``new`` with the slices of the ``stopped`` seeds taken from ``old``."""

    def pick(n, o):
        n, o = np.asarray(n), np.asarray(o)
        return np.where(stopped.reshape((-1,) + (1,) * (n.ndim - 1)), o, n)

    return jax.device_put(jax.tree.map(pick, jax.device_get(new), jax.device_get(old)))


class JaxBackend:
    """A JAX task: every chunk of iterations is one compiled program for all seeds. Its
    checkpointed state: the learner states and the rollout states (environments included)."""

    kind = "jax"
    format_version = 1  # a JAX task's checkpoint has not changed since version 1

    def __init__(self, learner: Learner, keys: jax.Array, chunk_sizes: list[int], eval_key):
        self.states = learner.init_seeds(keys)
        self.rollouts = learner.init_rollout_seeds(keys)
        # one program for every chunk: the last one may be shorter
        self._chunks = learner.compile_chunks(self.states, self.rollouts, max(chunk_sizes))
        self._outcomes = learner.reports_outcomes
        self._evaluate = learner.compile_evaluate(self.states, keys, outcomes=self._outcomes)
        self._eval_key = eval_key
        self._seeds = keys.shape[0]
        self.seconds: dict[str, float] = {}
        # Per-seed evaluation columns beyond the return (eval_win_rate, ...), from the latest
        # evaluation; empty for tasks that report no outcomes.
        self.eval_extras: dict[str, np.ndarray] = {}

    @staticmethod
    def state_shapes(learner: Learner, keys: jax.Array) -> dict[str, Any]:
        """The checkpointed state's shapes and dtypes (nothing is computed)."""
        return {
            "learner": jax.eval_shape(jax.vmap(learner.init), keys),
            "rollout": jax.eval_shape(jax.vmap(learner.init_rollout), keys),
        }

    def state(self) -> dict[str, Any]:
        return {"learner": self.states, "rollout": self.rollouts}

    def load(self, state: dict[str, Any]) -> None:
        self.states, self.rollouts = state["learner"], state["rollout"]

    def hold(self, stopped: np.ndarray, previous: dict[str, Any]) -> None:
        self.load(_hold(stopped, self.state(), previous))

    def checkpoint_items(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Nothing beyond the state: it holds the environments."""
        return {}, {}

    def finite(self) -> np.ndarray:
        return _seed_finite(self.states)

    def run(self, iterations: int) -> UpdateMetrics:
        count = np.int32(iterations)
        self.states, self.rollouts, metrics = self._chunks(self.states, self.rollouts, count)
        # [S, chunk size, ...] -> the [S, iterations, ...] that ran
        return jax.tree.map(lambda m: m[:, :iterations], jax.device_get(metrics))

    def evaluate(self, index: int) -> np.ndarray:
        keys = jax.random.split(jax.random.fold_in(self._eval_key, index), self._seeds)
        results = self._evaluate(self.states, keys)
        if not self._outcomes:
            return mean_returns(results)
        extras = jax.device_get(eval_outcome_metrics(results))
        self.eval_extras = {k: np.asarray(v) for k, v in extras.items()}
        return mean_returns(results.returns)

    def close(self) -> None:
        pass


class HostBackend:
    """A host task: environments stepped from Python, then the compiled update. Its
    checkpointed state: the learner states, the action-sampling keys and (recurrent networks)
    the hidden states, and the environments' complete states as the checkpoint's
    ``environments`` item where they can be saved (``checkpoint_items``). The environments are
    created at ``iteration`` (reset seeds derived from the seed and the iteration); a resumed
    run then puts the saved states back (``resume_environments``)."""

    kind = "host"
    format_version = 2

    def __init__(
        self, learner: Learner, task: Any, seeds: list[int], keys: jax.Array, iteration: int = 0
    ):
        config = learner.config
        self.states = learner.init_seeds(keys)
        self.rollout = HostRollout(task, learner, seeds, keys, config.env_workers, iteration)
        self.evaluator = HostEvaluator(task, learner, seeds, config.eval_episodes, 0)
        self.rollout.warm_up(self.states.actor_params, self._critic_params())
        self.update = learner.compile_update(self.states, self.rollout.trajectory_shapes())
        self.seconds = {"update": 0.0}
        self.eval_extras: dict[str, np.ndarray] = {}

    @staticmethod
    def state_shapes(learner: Learner, keys: jax.Array) -> dict[str, Any]:
        memory = {}
        if learner.recurrent:
            lead = (keys.shape[0], learner.config.n_envs)
            memory = jax.eval_shape(lambda: learner.fresh_memory(lead))
        return {
            "learner": jax.eval_shape(jax.vmap(learner.init), keys),
            "rollout": {"key": jax.ShapeDtypeStruct(keys.shape, keys.dtype), **memory},
        }

    def state(self) -> dict[str, Any]:
        return {"learner": self.states, "rollout": self.rollout.state()}

    def load(self, state: dict[str, Any]) -> None:
        self.states = state["learner"]
        self.rollout.load_state(state["rollout"])

    def checkpoint_items(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The checkpoint's further items and meta entries: the environments' states, or why
        they cannot be saved."""
        try:
            environments = self.rollout.save_environments()
        except EnvStateError as error:
            return {}, {"environments": {"saved": False, "reason": str(error)}}
        return {"environments": environments}, {"environments": {"saved": True}}

    def resume_environments(self, saved: dict[str, np.ndarray] | None) -> None:
        """Put the checkpoint's environments back (``checkpoint_items``); None: keep the fresh
        episodes the environments were created with."""
        self.rollout.load_environments(saved)

    def _critic_params(self) -> Any:
        """The critics' parameters where the rollout needs them (recurrent critics)."""
        return self.states.critic_params if self.rollout.recurrent else None

    def hold(self, stopped: np.ndarray, previous: dict[str, Any]) -> None:
        self.load(_hold(stopped, self.state(), previous))

    def finite(self) -> np.ndarray:
        return _seed_finite(self.states)

    def run(self, iterations: int) -> UpdateMetrics:
        metrics = []
        for _ in range(iterations):
            trajectory = self.rollout.collect(self.states.actor_params, self._critic_params())
            start = time.perf_counter()
            self.states, m = self.update(self.states, trajectory)
            metrics.append(jax.device_get(m))
            self.seconds["update"] += time.perf_counter() - start
        self.seconds.update(self.rollout.seconds)
        return jax.tree.map(lambda *xs: np.stack(xs, axis=1), *metrics)

    def evaluate(self, index: int) -> np.ndarray:
        return self.evaluator(self.states.actor_params, index)

    def close(self) -> None:
        self.rollout.close()
        self.evaluator.close()


def state_shapes(learner: Learner, task: Any, keys: jax.Array) -> dict[str, Any]:
    """The shapes and dtypes of a run's checkpointed state."""
    backend = HostBackend if is_host(task) else JaxBackend
    return backend.state_shapes(learner, keys)


# -- resuming ---------------------------------------------------------------------------------


@dataclass
class Resume:
    """A checked point to continue a run from (``prepare_resume``).

    step: the checkpoint's iteration (0 and no state: the run had none, it starts again);
    state / meta: the restored state and the checkpoint's meta; discard: newer checkpoints, to
    be removed when the run goes on (an older one was chosen). A host task's environments:
    ``environments``, the checkpoint's saved states (``HostBackend.checkpoint_items``), or
    None with ``fresh_episodes`` saying why the resumed run starts fresh episodes instead.
    """

    run_dir: Path
    step: int = 0
    state: Any = None
    meta: dict[str, Any] | None = None
    discard: list[int] = field(default_factory=list)
    environments: dict[str, np.ndarray] | None = None
    fresh_episodes: str | None = None


def load_run_config(run_dir: str | Path, progress: bool | None = None) -> TrainConfig:
    """The configuration of the run in ``run_dir``; a folder that is not a run is refused."""
    path = Path(run_dir)
    if not path.exists():
        raise CheckpointError(f"run folder {str(path)!r} does not exist")
    if not path.is_dir():
        raise CheckpointError(f"{str(path)!r} is a file, not a run folder")
    if not (path / "config.yaml").is_file():
        raise CheckpointError(
            f"{str(path)!r} is not a run folder (no config.yaml); give a folder lvmarl train wrote"
        )
    values = load_yaml(path / "config.yaml")
    values["out"] = str(path)
    if progress is not None:
        values["progress"] = progress
    try:
        return build(TrainConfig, values)
    except ConfigError as error:
        raise CheckpointError(f"{str(path / 'config.yaml')!r}: {error}") from None


def restore_checkpoint(
    checkpoints: Checkpoints, step: int, target: Any, digest: str
) -> tuple[Any, dict[str, Any]]:
    """``checkpoints.restore``; a refusal names the next older checkpoint, if there is one."""
    return _or_older(checkpoints, step, lambda: checkpoints.restore(step, target, digest))


def _or_older(checkpoints: Checkpoints, step: int, read: Any) -> Any:
    """``read()``; a refusal names the checkpoint older than ``step``, if there is one."""
    try:
        return read()
    except CheckpointError as error:
        older = [s for s in checkpoints.steps() if s < step]
        if not older:
            raise
        raise CheckpointError(f"{error}; try an older one with checkpoint={older[-1]}") from None


def _saved_environments(
    checkpoints: Checkpoints, step: int, meta: dict[str, Any]
) -> tuple[dict[str, np.ndarray] | None, str | None]:
    """A host checkpoint's environments, or None and why there are none."""
    if meta["format_version"] < 2:
        version = meta["format_version"]
        return None, f"checkpoint {step} has format version {version}, without environments"
    record = meta.get("environments", {})
    if not record.get("saved"):
        return None, f"the environments could not be saved ({record.get('reason')})"
    item = _or_older(
        checkpoints, step, lambda: checkpoints.restore_item(step, "environments", meta)
    )
    return item, None


def _finished_without_checkpoints(run_dir: Path) -> bool:
    import json

    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and summary.get("status", "finished") != "interrupted"


def prepare_resume(
    config: TrainConfig, task: Any, run_dir: str | Path, checkpoint: int | None = None
) -> Resume:
    """Check that the run in ``run_dir`` can go on from its latest checkpoint (or from
    ``checkpoint``, an iteration); raises ``CheckpointError`` (one line) and changes nothing
    otherwise. A run without any checkpoint (stopped before its first) starts again."""
    run_dir = Path(run_dir)
    # the configuration as the run resolved it (the task's own action space and time limit)
    config = with_task(config, task)
    checkpoints = Checkpoints(run_dir, writable=False)
    try:
        steps = checkpoints.steps()
        if not steps:
            if checkpoint is not None:
                raise CheckpointError(f"run folder {str(run_dir)!r} has no checkpoint")
            if _finished_without_checkpoints(run_dir):
                raise CheckpointError(
                    f"run {str(run_dir)!r} ended without checkpoints; nothing to resume"
                )
            return Resume(run_dir)
        step = steps[-1] if checkpoint is None else checkpoint
        if step not in steps:
            raise CheckpointError(
                f"no checkpoint {step} in {str(checkpoints.directory)!r}; "
                f"valid choices: {', '.join(map(str, steps))}"
            )
        learner = Learner(config, task)
        target = state_shapes(learner, task, seed_keys(config))
        state, meta = restore_checkpoint(checkpoints, step, target, config_digest(config))
        environments, fresh = None, None
        if is_host(task):
            environments, fresh = _saved_environments(checkpoints, step, meta)
    finally:
        checkpoints.close()
    if not metrics_prefix_ok(
        run_dir / "metrics.csv", meta["metrics_bytes"], meta["metrics_sha256"]
    ):
        raise CheckpointError(
            f"{str(run_dir / 'metrics.csv')!r} does not hold the rows checkpoint {step} covers "
            "(it was changed or truncated)"
        )
    if meta.get("complete"):
        raise CheckpointError(
            f"run {str(run_dir)!r} is complete at checkpoint {step} "
            f"({meta['iteration']} of {config.iterations} iterations); nothing to resume"
        )
    discard = [s for s in steps if s > step]
    return Resume(run_dir, step, state, meta, discard, environments, fresh)


# -- interrupts -------------------------------------------------------------------------------


def _say(text: str) -> None:
    tqdm.write(text, file=sys.stderr)


class _Interrupts:
    """While active, SIGINT and SIGTERM ask the run to stop after the current chunk (recorded
    in ``signal``); a second one stops it at once (KeyboardInterrupt)."""

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signum
        _say(
            f"lvmarl: {signal.Signals(signum).name}: finishing the current chunk, then writing "
            "a checkpoint (send it again to stop at once)"
        )

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


# -- the loop ---------------------------------------------------------------------------------


@dataclass
class _Book:
    """What the loop keeps across chunks, and across a resume (in the checkpoint's meta)."""

    iteration: int
    chunk: int
    initial_eval: list[float]
    eval_return: list[float | None]
    eval_history: list[dict[str, Any]]
    stopped: list[dict[str, Any]]
    segments: list[dict[str, Any]]
    # Per-seed evaluation columns beyond the return (eval_win_rate, ...; tasks that report
    # outcomes): at iteration 0 and from the latest evaluation (None for a stopped seed).
    initial_extras: dict[str, list[float]] = field(default_factory=dict)
    eval_extras: dict[str, list[float | None]] = field(default_factory=dict)

    @classmethod
    def start(cls, initial: np.ndarray, extras: Mapping[str, np.ndarray]) -> _Book:
        values = [float(x) for x in initial]
        columns = {name: [float(x) for x in v] for name, v in extras.items()}
        history = [{"iteration": 0, "env_steps": 0, "eval_return": values, **columns}]
        return cls(0, 0, values, list(values), history, [], [], columns, dict(columns))

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> _Book:
        return cls(**{k: meta[k] for k in cls.__dataclass_fields__ if k in meta})

    def to_meta(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def stopped_mask(self, seeds: int) -> np.ndarray:
        mask = np.zeros((seeds,), bool)
        for entry in self.stopped:
            mask[entry["index"]] = True
        return mask


def _first_nonfinite(metrics: UpdateMetrics, s: int) -> tuple[int, str, float] | None:
    """(index in the chunk, column name, value) of seed ``s``'s first non-finite checked
    metric, or None. metrics: [S, iterations, ...]."""
    found = None
    for name, by in CHECKED_METRICS:
        group = metrics.scalars if by is None else metrics.by_agent
        if name not in group:
            continue
        values = np.asarray(group[name][s])
        flat = values.reshape(values.shape[0], -1)
        bad = np.argwhere(~np.isfinite(flat))
        if len(bad) == 0:
            continue
        i, k = (int(v) for v in bad[0])
        if found is None or i < found[0]:
            found = (i, column_name(name, by, k), float(flat[i, k]))
    return found


def _check_seeds(
    metrics: UpdateMetrics,
    finite: np.ndarray,
    book: _Book,
    seeds: list[int],
    start: int,
) -> list[str]:
    """Stop every running seed with a non-finite checked metric or state in the chunk that
    began after iteration ``start``; returns the messages."""
    running = ~book.stopped_mask(len(seeds))
    messages = []
    for s, seed in enumerate(seeds):
        if not running[s]:
            continue
        found = _first_nonfinite(metrics, s)
        if found is not None:
            i, column, value = found
            reason = f"{column} is {value} at iteration {start + i + 1}"
        elif not finite[s]:
            reason = (
                f"its parameters or optimizer state are not finite after iteration {book.iteration}"
            )
        else:
            continue
        book.stopped.append({"index": s, "seed": seed, "iteration": start, "reason": reason})
        messages.append(
            f"lvmarl: seed {seed} stopped: {reason}; its last good state (iteration {start}) "
            "is kept and the other seeds go on"
        )
    return messages


def train(
    config: TrainConfig | Mapping[str, Any],
    out: Path | None = None,
    task: Task | None = None,
    resume: Resume | None = None,
    *,
    store_programs: bool = False,
    on_evaluation: Callable[[dict[str, Any]], str | None] | None = None,
) -> dict[str, Any]:
    """Train ``config.seeds`` seeds and write ``config.yaml``, ``metrics.csv``,
    ``summary.json`` and ``checkpoints/``; with ``resume`` (``prepare_resume``), continue the
    run in ``resume.run_dir`` instead. ``config`` may also be the keys to build one with, as in
    ``train({"algo": "clip_happo", "env": "mpe/simple_reference"})``: the presets apply exactly
    as on the command line (``make_config``).

    Returns the summary; its ``status`` is "finished", "interrupted" (SIGINT or SIGTERM; the
    signal is in ``signal``), "stopped" (every seed stopped on non-finite numbers) or "pruned"
    (``on_evaluation`` stopped it; the reason is in ``pruned``). The folder is created only
    after the task and algorithm are built.

    ``on_evaluation`` is called with each evaluation after training starts (the
    ``eval_history`` entry: iteration, env_steps, a value per seed of eval_return and of any
    other evaluation column); a string it returns stops the run after that chunk (its
    checkpoint written) as "pruned", for that reason (``lvmarl tune``'s pruning).

    ``store_programs`` keeps the traced programs of a built-in task between runs
    (training/program_store.py; ``lvmarl train`` does): a second run of the same configuration
    then skips tracing too. It takes ``task`` to be the one ``config.env`` names; leave it off
    in code that patches lvmarl's functions or passes a task of its own.
    """
    if not isinstance(config, TrainConfig):
        config = make_config(config)
    task = task if task is not None else make_task(config)
    cache_folder = compile_cache.configure(config.compile_cache)
    config = with_task(config, task)
    learner = Learner(config, task)
    if store_programs:
        learner.programs = program_store.store_for(config, cache_folder)
    if resume is not None:
        out = resume.run_dir
    else:
        if out is None:
            config, out = prepare_out_dir(config)
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(config, out / "config.yaml")

    seeds = seed_ids(config)
    keys = seed_keys(config)
    chunk_sizes = _chunks(config.iterations, config.log_interval)
    start_iteration = resume.step if resume is not None else 0
    with _Interrupts() as interrupts:
        compile_start = time.perf_counter()
        if is_host(task):
            backend: JaxBackend | HostBackend = HostBackend(
                learner, task, seeds, keys, start_iteration
            )
        else:
            backend = JaxBackend(learner, keys, chunk_sizes, eval_base_key(config))
        if resume is not None and resume.state is not None:
            backend.load(resume.state)
            if isinstance(backend, HostBackend):
                backend.resume_environments(resume.environments)
        compile_seconds = time.perf_counter() - compile_start
        try:
            return _train_loop(
                config,
                out,
                backend,
                seeds,
                chunk_sizes,
                compile_seconds,
                resume,
                interrupts,
                on_evaluation,
            )
        finally:
            backend.close()


def _latest_win_rate(
    metrics: UpdateMetrics,
    eval_extras: Mapping[str, list[float | None]],
    running: np.ndarray,
) -> float | None:
    """The win rate the progress bar shows, over the running seeds: the evaluation's if one just
    ran, else the latest iteration's training win rate; None for tasks without wins."""
    if "eval_win_rate" in eval_extras:
        shown = [v for v in eval_extras["eval_win_rate"] if v is not None]
        return float(np.mean(shown)) if shown else None
    if "win_rate" in metrics.scalars:
        latest = np.asarray(metrics.scalars["win_rate"])[running, -1]
        latest = latest[np.isfinite(latest)]  # NaN: no episode ended in that iteration
        return float(latest.mean()) if latest.size else None
    return None


def _train_loop(
    config: TrainConfig,
    out: Path,
    backend: JaxBackend | HostBackend,
    seeds: list[int],
    chunk_sizes: list[int],
    compile_seconds: float,
    resume: Resume | None,
    interrupts: _Interrupts,
    on_evaluation: Callable[[dict[str, Any]], str | None] | None = None,
) -> dict[str, Any]:
    batch = config.batch_size
    checkpoints = Checkpoints(out, keep=config.keep_checkpoints)
    meta = resume.meta if resume is not None else None
    if resume is not None:
        for step in resume.discard:
            checkpoints.delete(step)
    if meta is not None:
        book = _Book.from_meta(meta)
        writer = MetricsWriter.resume(
            out / "metrics.csv", meta["metrics_bytes"], meta["metrics_sha256"]
        )
    else:
        book = _Book.start(backend.evaluate(0), backend.eval_extras)
        (out / "metrics.csv").unlink(missing_ok=True)
        writer = MetricsWriter(out / "metrics.csv")
    # a resumed run logs on into the same TensorBoard folders and as new offline W&B runs
    loggers = Loggers(config.logger, out, to_dict(config))
    segment = {
        "start_iteration": book.iteration,
        "end_iteration": book.iteration,
        "wall_seconds": 0.0,
        "compile_seconds": round(compile_seconds, 3),
    }
    progress = Progress(
        config.iterations * batch,
        config.progress,
        f"{config.algo} {config.env}",
        initial=book.iteration * batch,
    )
    head = f"{config.algo} on {config.env}: {len(seeds)} seed(s), {config.iterations} iterations "
    head += f"of {batch} steps; compiled in {compile_seconds:.1f}s; "
    if meta is not None:
        head += f"resumed at iteration {book.iteration} (checkpoint {resume.step})"
    else:
        head += f"initial eval return {np.mean(book.initial_eval):.2f}"
    progress.write(head)
    if meta is not None and resume.fresh_episodes is not None:
        progress.write(
            f"lvmarl: warning: {resume.fresh_episodes}: the environments start fresh episodes, "
            "so the numbers from here on differ from an uninterrupted run's"
        )

    train_seconds = 0.0
    last_checkpoint = resume.step if meta is not None else None
    checkpoint_failed = None
    warned_unsaved: list[str] = []  # the environments cannot be saved (said once)

    def save() -> None:
        nonlocal last_checkpoint, checkpoint_failed
        if last_checkpoint == book.iteration:
            return
        segment.update(end_iteration=book.iteration, wall_seconds=round(train_seconds, 3))
        writer.sync()
        document = dict(
            book.to_meta(),
            segments=[*book.segments, segment],
            config_digest=config_digest(config),
            config=to_dict(config),
            backend=backend.kind,
            metrics_bytes=writer.size,
            metrics_sha256=writer.sha256(),
            complete=bool(book.iteration == config.iterations or stopped.all()),
        )
        items, notes = backend.checkpoint_items()
        document.update(notes)
        unsaved = notes.get("environments", {}).get("reason")
        if unsaved is not None and not warned_unsaved:
            warned_unsaved.append(unsaved)
            progress.write(
                f"lvmarl: warning: the environments cannot be saved ({unsaved}); a run resumed "
                "from these checkpoints starts fresh episodes"
            )
        try:
            checkpoints.save(
                book.iteration, backend.state(), document, items, backend.format_version
            )
        except OSError as error:  # a full disk: keep the previous checkpoints and go on
            checkpoint_failed = f"{type(error).__name__}: {error}"
            progress.write(
                f"lvmarl: the checkpoint at iteration {book.iteration} could not be written "
                f"({checkpoint_failed}); the previous ones are kept"
            )
            return
        last_checkpoint = book.iteration
        checkpoint_failed = None
        write_summary("running")

    def write_summary(status: str) -> dict[str, Any]:
        segment.update(end_iteration=book.iteration, wall_seconds=round(train_seconds, 3))
        summary = _summary(
            config,
            seeds,
            book,
            segment,
            status,
            interrupts.signal,
            None if last_checkpoint is None else checkpoints.path(last_checkpoint),
            checkpoint_failed,
            backend.seconds,
            resume,
        )
        if status == "pruned":
            summary["pruned"] = pruned
        write_json(out / "summary.json", summary)
        return summary

    stopped = book.stopped_mask(len(seeds))
    pruned: str | None = None
    next_eval = _next_multiple(book.iteration, config.eval_interval)
    next_checkpoint = _next_multiple(book.iteration, config.checkpoint_interval)
    try:
        for index in range(book.chunk, len(chunk_sizes)):
            if interrupts.signal is not None:
                break
            size = chunk_sizes[index]
            previous = backend.state()
            start = time.perf_counter()
            metrics = backend.run(size)
            chunk_start = book.iteration
            book.iteration += size
            book.chunk = index + 1
            for message in _check_seeds(metrics, backend.finite(), book, seeds, chunk_start):
                progress.write(message)
            stopped = book.stopped_mask(len(seeds))
            if stopped.any():
                backend.hold(stopped, previous)
            del previous
            train_seconds += time.perf_counter() - start

            iteration = book.iteration
            evaluated = iteration >= next_eval or iteration == config.iterations
            if evaluated:
                returns = backend.evaluate(iteration)
                book.eval_return = [None if stopped[s] else float(r) for s, r in enumerate(returns)]
                book.eval_extras = {
                    name: [None if stopped[s] else float(v) for s, v in enumerate(values)]
                    for name, values in backend.eval_extras.items()
                }
                book.eval_history.append(
                    {
                        "iteration": iteration,
                        "env_steps": iteration * batch,
                        "eval_return": book.eval_return,
                        **book.eval_extras,
                    }
                )
                next_eval = _next_multiple(iteration, config.eval_interval)
                if on_evaluation is not None and iteration < config.iterations:
                    pruned = on_evaluation(book.eval_history[-1])
                    if pruned is not None:
                        progress.write(f"lvmarl: {pruned}")
            rows = []
            for s_index, seed in enumerate(seeds):
                if stopped[s_index]:
                    continue
                seed_metrics = jax.tree.map(lambda v, s=s_index: v[s], metrics)
                for i in range(size):
                    row = flatten_iteration(seed_metrics, i)
                    row["seed"] = seed
                    row["iteration"] = iteration - size + i + 1
                    last = i == size - 1
                    row["eval_return"] = book.eval_return[s_index] if evaluated and last else ""
                    for name, values in book.eval_extras.items():
                        row[name] = values[s_index] if evaluated and last else ""
                    rows.append(row)
            writer.write(rows)
            # the columns are the same for every seed: seed 0's name them
            loggers.write(rows, logger_tags(jax.tree.map(lambda v: v[0], metrics)))
            running = ~stopped
            train_return = metrics.scalars["train_return"]
            latest = train_return[running, -1] if running.any() else np.array([np.nan])
            latest = float(np.nanmean(latest)) if np.isfinite(latest).any() else math.nan
            shown = [r for r in book.eval_return if r is not None]
            progress.update(
                size * batch,
                latest,
                float(np.mean(shown)) if evaluated and shown else None,
                win_rate=_latest_win_rate(metrics, book.eval_extras if evaluated else {}, running),
            )
            if (
                iteration >= next_checkpoint
                or iteration == config.iterations
                or interrupts.signal is not None
                or stopped.all()
                or pruned is not None
            ):
                save()
                next_checkpoint = _next_multiple(iteration, config.checkpoint_interval)
            if stopped.all() or pruned is not None:
                break
        if interrupts.signal is not None:
            save()  # (stopped during compilation, or at a chunk already saved: no new one)
    finally:
        writer.close()
        loggers.close()
        progress.close()
        checkpoints.close()

    if stopped.all():
        status = "stopped"
    elif book.iteration == config.iterations:
        status = "finished"
    elif pruned is not None:
        status = "pruned"
    else:
        status = "interrupted"
    return write_summary(status)


def _summary(
    config: TrainConfig,
    seeds: list[int],
    book: _Book,
    segment: dict[str, Any],
    status: str,
    signal_number: int | None,
    checkpoint: Path | None,
    checkpoint_error: str | None,
    timing: dict[str, float],
    resume: Resume | None,
) -> dict[str, Any]:
    """summary.json: "running" (written with every checkpoint), "finished", "interrupted",
    "stopped" or "pruned"."""
    batch = config.batch_size
    segments = [*book.segments, segment]
    stopped = {e["index"]: e for e in book.stopped}
    seed_status = []
    for s, seed in enumerate(seeds):
        if s in stopped:
            entry = stopped[s]
            seed_status.append(
                {
                    "seed": seed,
                    "status": "stopped",
                    "iteration": entry["iteration"],
                    "reason": entry["reason"],
                }
            )
        else:
            state = "finished" if status in ("finished", "stopped") else status
            seed_status.append({"seed": seed, "status": state, "iteration": book.iteration})
    final = [r for r in book.eval_return if r is not None]
    wall = segment["wall_seconds"]
    steps = (book.iteration - segment["start_iteration"]) * batch * (len(seeds) - len(stopped))
    return {
        "algo": config.algo,
        "env": config.env,
        "seeds": seeds,
        "status": status,
        "signal": signal.Signals(signal_number).name if signal_number else None,
        "seed_status": seed_status,
        "env_steps": book.iteration * batch,
        "iterations": book.iteration,
        "wall_seconds": wall,
        "compile_seconds": segment["compile_seconds"],
        "sps": round(steps / max(wall, 1e-9), 1),
        "total_wall_seconds": round(sum(s["wall_seconds"] for s in segments), 3),
        "resumed_from": None
        if resume is None or resume.meta is None
        else {
            "iteration": resume.step,
            "checkpoint": str(resume.run_dir / "checkpoints" / str(resume.step)),
            # a host task's environments: the checkpoint's, or fresh episodes (and why)
            "environments": "fresh episodes" if resume.fresh_episodes else "restored",
            "fresh_episodes_reason": resume.fresh_episodes,
        },
        "segments": segments,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "checkpoint_error": checkpoint_error,
        "timing_seconds": {k: round(v, 3) for k, v in timing.items()},
        "initial_eval_return": book.initial_eval,
        "final_eval_return": book.eval_return,
        "final_eval_return_mean": float(np.mean(final)) if final else None,
        "eval_history": book.eval_history,
        **{f"initial_{name}": values for name, values in book.initial_extras.items()},
        **{f"final_{name}": values for name, values in book.eval_extras.items()},
        "config": to_dict(config),
        "versions": {
            "lvmarl": __version__,
            "jax": jax.__version__,
            "python": platform.python_version(),
            "backend": jax.default_backend(),
        },
    }
