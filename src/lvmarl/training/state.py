"""The learner's state of one seed (stacked over seeds [S, ...] when several train).

``LearnerState`` is everything the update changes. Where a compiled (JAX) rollout stands is
apart, in ``rollout.jax_rollout.RolloutState``, so that the same update serves environments
stepped inside the compiled program and environments stepped from Python, whose state never
enters JAX.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from lvmarl.algorithms.value_norm import ValueNormState


@struct.dataclass
class LearnerState:
    """actor_params / actor_opt_state: leading axis P (N agents, or 1 when shared); the optimizer
    state is what the actors' step's ``init`` makes (PPO's and CoPPO's Adam; empty, ``()``, for
    TRPO, whose steps keep none).
    critic_params / critic_opt_state / value_norm: leading axis C (1 centralized, or N local);
    the critics' Adam state (``CriticStep.init``).
    key: the update's randomness (agent order, minibatches); iteration, env_steps: counters.
    """

    actor_params: Any
    actor_opt_state: Any
    critic_params: Any
    critic_opt_state: Any
    value_norm: ValueNormState
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array
