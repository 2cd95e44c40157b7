"""All training state of one seed in one pytree (stacked over seeds by ``vmap``)."""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from lvmarl.algorithms.value_norm import ValueNormState
from lvmarl.envs.base import Observation


@struct.dataclass
class TrainState:
    """actor_params / actor_opt_state: leading axis P (N agents, or 1 when shared).
    critic_params / critic_opt_state / value_norm: leading axis C (1 centralized, or N local).
    env_state / observation: leading axis E (parallel environments).
    """

    actor_params: Any
    actor_opt_state: Any
    critic_params: Any
    critic_opt_state: Any
    value_norm: ValueNormState
    env_state: Any
    observation: Observation
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array
