"""The two ways a chunk of iterations runs, behind one ``Backend`` protocol.

``JaxBackend``: a JAX task, where a chunk is one compiled program for all seeds (rollout and
update, ``iterations`` times), or, with ``overlap``, each iteration the rollout's program and
then the actors' and the critics' at once (``overlap.py``). ``HostBackend``: a host task, whose
environments are stepped from Python (``rollout/host_rollout.py``) before each call of the same
compiled update (split the same way with ``overlap``).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Protocol

import jax
import numpy as np

from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.envs.host import is_host
from lvmarl.envs.snapshot import EnvStateError
from lvmarl.rollout.acting import Acting
from lvmarl.rollout.host_rollout import HostEvaluator, HostRollout
from lvmarl.rollout.jax_evaluation import JaxEvaluator, eval_outcome_metrics
from lvmarl.runs.program_store import LoweredProgram, Lowering, compile_together
from lvmarl.training.learner import Learner
from lvmarl.training.nan_guard import hold_stopped, seed_finite
from lvmarl.training.overlap import OverlappedUpdate, side_lowerings
from lvmarl.training.program import TrainingProgram


class Backend(Protocol):
    """What the loop asks of a task's backend. The state is stacked over seeds [S, ...]."""

    kind: ClassVar[str]  # "jax" or "host", recorded in the checkpoints
    format_version: ClassVar[int]  # of the checkpoints it writes
    # seconds spent by part (host tasks: the update, the environments, the policy)
    seconds: dict[str, float]
    # per-seed evaluation columns beyond the return (eval_win_rate, ...) from the latest
    # evaluation; empty for tasks that report no outcomes
    eval_extras: dict[str, np.ndarray]

    def state(self) -> dict[str, Any]:
        """The checkpointed state: ``{"learner": ..., "rollout": ...}``."""
        ...

    def load(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (one ``state()`` returned, or a checkpoint's)."""
        ...

    def hold(self, stopped: np.ndarray, previous: dict[str, Any]) -> None:
        """Put the ``stopped`` seeds [S] back to their slices of ``previous``."""
        ...

    def finite(self) -> np.ndarray:
        """[S] bool: every seed's learner state is finite."""
        ...

    def checkpoint_items(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """A checkpoint's items beyond the state, and entries for its meta."""
        ...

    def run(self, iterations: int) -> UpdateMetrics:
        """Train ``iterations`` iterations; the metrics are [S, iterations, ...] on the host."""
        ...

    def evaluate(self, index: int) -> np.ndarray:
        """Evaluation ``index`` (the iteration it follows): the mean return [S] of each seed."""
        ...

    def close(self) -> None:
        """Stop the environments' workers, if any."""
        ...


def _stacked(metrics: list[UpdateMetrics]) -> UpdateMetrics:
    """Each iteration's metrics [S, ...] -> the chunk's [S, iterations, ...]."""
    return jax.tree.map(lambda *xs: np.stack(xs, axis=1), *metrics)


def mean_returns(returns: np.ndarray) -> np.ndarray:
    """[S, K] episode returns -> [S] means (float64 sums, float32 results)."""
    return np.asarray(returns, np.float64).mean(axis=1).astype(np.float32)


class JaxBackend:
    """A JAX task: all seeds' iterations in compiled programs, either every chunk of
    iterations as one program (``TrainingProgram.compile_chunks``) or, with ``overlap``, each
    iteration as its rollout's program, then the actors' and the critics' programs at once
    (``training/overlap.py``). Its checkpointed state: the learner states and the rollout
    states (environments included)."""

    kind = "jax"
    format_version = 1  # a JAX task's checkpoint has not changed since version 1

    def __init__(self, learner: Learner, keys: jax.Array, chunk_sizes: list[int], eval_key):
        # Every program is traced in turn and compiled while the next is traced; the states
        # are made once their programs are compiled (``compile_together``).
        acting = Acting(learner)
        program = TrainingProgram(learner, acting)
        evaluator = JaxEvaluator(learner)
        self._outcomes = learner.reports_outcomes
        self._update: OverlappedUpdate | None = None
        seeds = keys.shape[0]

        def learner_states(lowered: dict[str, LoweredProgram]) -> Any:
            return learner.seed_shapes(lowered["init"].out_info, seeds)

        def training(lowered: dict[str, LoweredProgram]) -> LoweredProgram:
            states, rollouts = learner_states(lowered), lowered["init_rollout"].out_info
            if learner.config.overlap:
                return program.lower_rollout_and_prepare(states, rollouts)
            # one program for every chunk: the last one may be shorter
            return program.lower_chunks(states, rollouts, max(chunk_sizes))

        lowerings: dict[str, Lowering] = {
            "init": lambda _: learner.lower_init(),
            "init_rollout": lambda _: acting.lower_init_rollout(keys),
            "training": training,
        }
        if learner.config.overlap:
            # the sides' inputs are what the rollout-and-prepare program returns
            lowerings |= side_lowerings(
                learner, lambda lowered: (learner_states(lowered), lowered["training"].out_info[1])
            )
        lowerings["evaluate"] = lambda lowered: evaluator.lower_evaluate(
            learner_states(lowered), keys, outcomes=self._outcomes
        )
        compiled = compile_together(lowerings)
        self.states = learner.init_seeds(keys, compiled["init"])
        self.rollouts = compiled["init_rollout"](keys)
        self._evaluate = compiled["evaluate"]
        if learner.config.overlap:
            self._front = compiled["training"]
            self._update = OverlappedUpdate(compiled)
        else:
            self._chunks = compiled["training"]
        self._eval_key = eval_key
        self._seeds = seeds
        self.seconds: dict[str, float] = {}
        self.eval_extras: dict[str, np.ndarray] = {}

    @staticmethod
    def state_shapes(learner: Learner, keys: jax.Array) -> dict[str, Any]:
        """The checkpointed state's shapes and dtypes (nothing is computed)."""
        return {
            "learner": jax.eval_shape(jax.vmap(learner.init), keys),
            "rollout": jax.eval_shape(jax.vmap(Acting(learner).init_rollout), keys),
        }

    def state(self) -> dict[str, Any]:
        return {"learner": self.states, "rollout": self.rollouts}

    def load(self, state: dict[str, Any]) -> None:
        self.states, self.rollouts = state["learner"], state["rollout"]

    def hold(self, stopped: np.ndarray, previous: dict[str, Any]) -> None:
        self.load(hold_stopped(stopped, self.state(), previous))

    def checkpoint_items(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Nothing beyond the state: it holds the environments."""
        return {}, {}

    def finite(self) -> np.ndarray:
        return seed_finite(self.states)

    def run(self, iterations: int) -> UpdateMetrics:
        if self._update is None:
            count = np.int32(iterations)
            self.states, self.rollouts, metrics = self._chunks(self.states, self.rollouts, count)
            # [S, chunk size, ...] -> the [S, iterations, ...] that ran
            return jax.tree.map(lambda m: m[:, :iterations], jax.device_get(metrics))
        metrics = []
        for _ in range(iterations):
            shuffles = self._update.shuffle(self.states)
            self.rollouts, inputs = self._front(self.states, self.rollouts)
            self.states, iteration_metrics = self._update(self.states, inputs, shuffles)
            metrics.append(iteration_metrics)
        return _stacked(jax.device_get(metrics))

    def evaluate(self, index: int) -> np.ndarray:
        keys = jax.random.split(jax.random.fold_in(self._eval_key, index), self._seeds)
        results = self._evaluate(self.states, keys)
        if not self._outcomes:
            return mean_returns(results)
        extras = jax.device_get(eval_outcome_metrics(results))
        self.eval_extras = {k: np.asarray(v) for k, v in extras.items()}
        return mean_returns(results.returns)

    def close(self) -> None:
        if self._update is not None:
            self._update.close()


class HostBackend:
    """A host task: environments stepped from Python, then the compiled update (with
    ``overlap``, ``Learner.prepare``'s program, then the actors' and the critics' at once:
    ``training/overlap.py``).

    Its checkpointed state: the learner states, the action-sampling keys and (recurrent
    networks) the hidden states, and the environments' complete states as the checkpoint's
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
        trajectories = self.rollout.trajectory_shapes()
        self._overlapped: OverlappedUpdate | None = None
        if config.overlap:
            compiled = compile_together(
                {
                    "prepare": lambda _: learner.lower_prepare(self.states, trajectories),
                    **side_lowerings(
                        learner, lambda lowered: (self.states, lowered["prepare"].out_info)
                    ),
                }
            )
            prepare = compiled["prepare"]
            overlapped = OverlappedUpdate(compiled)
            self._overlapped = overlapped

            def update(states, trajectory):
                shuffles = overlapped.shuffle(states)
                return overlapped(states, prepare(states, trajectory), shuffles)

            self.update = update
        else:
            self.update = learner.compile_update(self.states, trajectories)
        self.seconds = {"update": 0.0}
        self.eval_extras: dict[str, np.ndarray] = {}

    @staticmethod
    def state_shapes(learner: Learner, keys: jax.Array) -> dict[str, Any]:
        lead = (keys.shape[0], learner.config.n_envs)
        memory = jax.eval_shape(lambda: Acting(learner).fresh_memory(lead))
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
        self.load(hold_stopped(stopped, self.state(), previous))

    def finite(self) -> np.ndarray:
        return seed_finite(self.states)

    def run(self, iterations: int) -> UpdateMetrics:
        metrics = []
        for _ in range(iterations):
            trajectory = self.rollout.collect(self.states.actor_params, self._critic_params())
            start = time.perf_counter()
            self.states, m = self.update(self.states, trajectory)
            metrics.append(jax.device_get(m))
            self.seconds["update"] += time.perf_counter() - start
        self.seconds.update(self.rollout.seconds)
        return _stacked(metrics)

    def evaluate(self, index: int) -> np.ndarray:
        return self.evaluator(self.states.actor_params, index)

    def close(self) -> None:
        self.rollout.close()
        self.evaluator.close()
        if self._overlapped is not None:
            self._overlapped.close()


def backend_class(task: Any) -> type[JaxBackend] | type[HostBackend]:
    """The backend a task trains with: host tasks step their environments from Python."""
    return HostBackend if is_host(task) else JaxBackend


def state_shapes(learner: Learner, task: Any, keys: jax.Array) -> dict[str, Any]:
    """The shapes and dtypes of a run's checkpointed state."""
    return backend_class(task).state_shapes(learner, keys)
