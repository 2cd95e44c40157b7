"""Evaluation on a JAX task: fresh episodes of every seed's policies in one compiled program
(the host tasks' counterpart is ``host_rollout.HostEvaluator``)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from lvmarl.algorithms.batching import map_leading
from lvmarl.rollout.jax_rollout import Evaluation, evaluate_episodes, outcome_means
from lvmarl.runs.program_store import LoweredProgram, lower_program


class JaxEvaluator:
    """Evaluation episodes of the policies of ``learner`` (a ``training.learner.Learner``),
    from the learner states of every seed (``training.state.LearnerState`` [S, ...]: their
    ``actor_params``); recurrent policies step with their hidden states (chosen once, here)."""

    def __init__(self, learner: Any):
        self.learner = learner
        self._apply_step = learner.policy_step if learner.recurrent else None

    def evaluate_seeds(
        self,
        states: Any,
        keys: jax.Array,
        episodes: int | None = None,
        deterministic: bool = True,
        outcomes: bool = False,
        record: Any = None,
    ) -> Any:
        """Team returns [S, episodes] of every seed's policies: the policies' modes
        (``deterministic``) or sampled actions; ``episodes`` defaults to ``eval_episodes``.
        With ``outcomes``: an ``Evaluation`` of the returns [S, episodes] and each episode's
        outcome (fields [S, episodes]; ``eval_outcome_metrics`` summarizes it). With ``record``
        (a function of the environment states, as ``evaluate_episodes`` takes): the
        ``Evaluation`` and the ``Recording`` of every step, both stacked [S, ...]."""
        learner = self.learner
        episodes = episodes or learner.config.eval_episodes

        def one(state, key):
            result = evaluate_episodes(
                learner.task,
                learner.policy,
                learner.agent_params(state.actor_params),
                key,
                episodes,
                deterministic,
                apply_step=self._apply_step,
                hidden_size=learner.hidden_size,
                record=record,
            )
            return result if outcomes or record is not None else result.returns

        return map_leading(one, (states, keys))

    def compile_evaluate(self, states, keys, episodes=None, deterministic=True, outcomes=False):
        """``evaluate_seeds`` compiled for these shapes: (states, keys) -> returns [S, K] (an
        ``Evaluation`` with ``outcomes``)."""
        return self.lower_evaluate(states, keys, episodes, deterministic, outcomes).compile()

    def lower_evaluate(
        self, states, keys, episodes=None, deterministic=True, outcomes=False
    ) -> LoweredProgram:
        """``compile_evaluate``'s program for states and keys of these shapes (arrays or
        ``jax.ShapeDtypeStruct``), traced through the program store and not yet compiled."""
        name = f"evaluate-{episodes}-{deterministic}-{outcomes}"

        def evaluate(states, keys):
            return self.evaluate_seeds(states, keys, episodes, deterministic, outcomes)

        return lower_program(self.learner.programs, name, evaluate, states, keys)


def eval_outcome_metrics(evaluation: Evaluation) -> dict[str, jax.Array]:
    """Per seed [S] from an evaluation's outcomes [S, K] (every episode ends within the task's
    time limit): ``eval_win_rate``, ``eval_episode_length`` and ``eval_dead_fraction``."""
    ended = jnp.ones_like(evaluation.returns)
    metrics = jax.vmap(outcome_means)(evaluation.outcome, ended)
    return {f"eval_{name}": value for name, value in metrics.items()}
