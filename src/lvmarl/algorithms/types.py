"""Data passed between the update schemes and the per-agent trust-region steps."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

# (params, obs [B, D], action_mask [B, A]) -> a distribution over the B samples; with recurrent
# networks obs is ``Chunks`` and the distribution is over [B, L]
PolicyApply = Callable[[Any, Any, jax.Array], Any]


class Chunks(NamedTuple):
    """Network inputs of B chunks of L consecutive steps (recurrent networks), in place of the
    [B, D] inputs of single steps.

    inputs: [B, L, D]; hidden: [B, H], the recurrent state before each chunk's first step (as the
    rollout had it); start: [B, L], 1 where a step starts an episode (its state is zeroed).
    """

    inputs: jax.Array
    hidden: jax.Array
    start: jax.Array


class ActorBatch(NamedTuple):
    """One agent's (or one shared policy's) training samples, B of them.

    With recurrent networks a sample is a chunk of L steps: obs is ``Chunks`` and every other
    field gains an [L] axis after [B] (actions [B, L, A], old_log_prob [B, L], ...).

    obs: [B, D_obs]; action_mask: [B, A]; actions: [B, A]; old_log_prob: [B] (joint over
    action dimensions, under the rollout policy); advantage: [B] (normalized); active: [B].
    """

    obs: jax.Array
    action_mask: jax.Array
    actions: jax.Array
    old_log_prob: jax.Array
    advantage: jax.Array
    active: jax.Array


# (params, opt_state, minibatch, weight [b], learning_rate []) -> (params, opt_state, metrics)
StepUpdate = Callable[
    [Any, Any, ActorBatch, jax.Array, jax.Array],
    tuple[Any, Any, dict[str, jax.Array]],
]


class ActorStep(NamedTuple):
    """One trust-region step of an actor on one minibatch, after the init/update contract of an
    optax ``GradientTransformation``.

    init(params) -> opt_state: the state a parameter set starts from (``schemes.init_opt_state``
        makes every set's); the step owns it, so a step without one (TRPO's) gives ``()``.
    update(params, opt_state, minibatch, weight [b], learning_rate []) ->
        (params, opt_state, metrics: dict of scalars): one optimizer step (PPO: one Adam step;
        TRPO: one natural-gradient step with its line search).
    epochs, num_minibatches: how many passes over an agent's samples the update scheme makes,
        and into how many shuffled minibatches it cuts each pass (TRPO: one pass, one batch).

    The update schemes (``lvmarl.algorithms.schemes``) own the loops over epochs × minibatches ×
    agents and call ``update`` once per minibatch and agent; metrics are averaged over the
    calls. A joint step (CoPPO's) takes every agent's minibatch at once: params [P, ...] (in
    ``init`` too), minibatch [N, b], weight [N, b], and reports metrics [N].
    """

    init: Callable[[Any], Any]
    update: StepUpdate
    epochs: int = 1
    num_minibatches: int = 1


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ mask·x / Σ mask over all entries (x, mask: same shape, mask 0/1) -> []."""
    return (x * mask).sum() / jax.numpy.maximum(mask.sum(), 1.0)


def masked_variance(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Population variance of x over the entries where mask is 1 -> []."""
    mean = masked_mean(x, mask)
    return masked_mean((x - mean) ** 2, mask)


def normalize_advantages(advantage: jax.Array, active: jax.Array, eps: float = 1e-5) -> jax.Array:
    """(A − mean) / (std + eps) over active samples; advantage, active: [B]."""
    mean = masked_mean(advantage, active)
    std = jax.numpy.sqrt(masked_variance(advantage, active))
    return (advantage - mean) / (std + eps)
