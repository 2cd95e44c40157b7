"""Training state of one seed, in two pytrees (stacked over seeds by ``vmap``).

``LearnerState`` is everything the update changes; ``RolloutState`` is where a compiled (JAX)
rollout stands. They are kept apart so that the same update serves environments stepped inside
the compiled program and environments stepped from Python, whose state never enters JAX.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from lvmarl.algorithms.value_norm import ValueNormState
from lvmarl.envs.base import Observation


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


@struct.dataclass
class RolloutState:
    """A compiled rollout's position: env_state / observation with leading axis E (parallel
    environments); key: the randomness of actions and environment steps.

    Recurrent networks only (None otherwise, so an MLP run's state is unchanged): the hidden
    states before the next step, actor_hidden [E, N, H] and critic_hidden [E, V, H] (V value
    channels), and start [E], 1 where the next observation starts an episode. They follow the
    episodes, so they live here, and a checkpoint of this state resumes them exactly.
    """

    env_state: Any
    observation: Observation
    key: jax.Array
    actor_hidden: Any = None
    critic_hidden: Any = None
    start: Any = None
