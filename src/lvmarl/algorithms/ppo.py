"""The PPO actor step (docs/algorithms.md, "PPO step"): the clipped surrogate with the previous
agents' weight outside the min, a masked-mean entropy bonus, Adam with a global grad-norm clip. The
step is one Adam step on one minibatch; the update scheme makes the ``ppo_epochs`` passes over the
batch in ``num_minibatches`` shuffled minibatches (``lvmarl.algorithms.schemes``)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from lvmarl.algorithms.types import (
    ActorBatch,
    ActorStep,
    PolicyApply,
    masked_mean,
    masked_variance,
)


def ppo_loss(
    params: Any,
    apply: PolicyApply,
    batch: ActorBatch,
    weight: jax.Array,
    clip: float,
    entropy_coef: float,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = −Σ act·w·min(r Â, clip(r, 1±ε) Â)/Σ act − c_ent·H̄.  weight: [B]."""
    dist = apply(params, batch.obs, batch.action_mask)
    log_prob = dist.log_prob(batch.actions)
    log_ratio = log_prob - batch.old_log_prob
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * batch.advantage
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * batch.advantage
    policy_loss = -masked_mean(weight * jnp.minimum(unclipped, clipped), batch.active)
    entropy = masked_mean(dist.entropy(), batch.active)
    metrics = {
        "policy_loss": policy_loss,
        "entropy": entropy,
        "clip_fraction": masked_mean(
            (jnp.abs(ratio - 1.0) > clip).astype(jnp.float32), batch.active
        ),
        # the low-variance estimator of KL(old ‖ new): E[(r − 1) − log r]
        "approx_kl": masked_mean(ratio - 1.0 - log_ratio, batch.active),
    }
    return policy_loss - entropy_coef * entropy, metrics


def make_optimizer(max_grad_norm: float, adam_eps: float) -> optax.GradientTransformation:
    """Global-norm clip then Adam's scaling; the (possibly decayed) learning rate is applied by
    the caller, so one optimizer state serves any schedule."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.scale_by_adam(eps=adam_eps))


def apply_updates(params: Any, updates: Any, learning_rate: jax.Array) -> Any:
    return jax.tree.map(lambda p, u: p - learning_rate * u, params, updates)


def make_ppo_step(
    apply: PolicyApply,
    optimizer: optax.GradientTransformation,
    *,
    clip: float,
    entropy_coef: float,
    epochs: int,
    num_minibatches: int,
) -> ActorStep:
    """Build the per-agent PPO step (an ``ActorStep``): one Adam step on one minibatch.

    Metrics of a minibatch: those of ``ppo_loss``, ``grad_norm`` (global norm before the clip)
    and ``adv_variance``, the variance of ``weight · Â`` over its active samples
    (docs/algorithms.md, "The diagnostic"); the scheme averages them over the epoch×minibatch
    updates.
    """

    def update(params, opt_state, batch: ActorBatch, weight: jax.Array, lr):
        grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)
        (_, metrics), grads = grad_fn(params, apply, batch, weight, clip, entropy_coef)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = apply_updates(params, updates, lr)
        metrics["grad_norm"] = optax.tree.norm(grads)
        metrics["adv_variance"] = masked_variance(weight * batch.advantage, batch.active)
        return params, opt_state, metrics

    return ActorStep(optimizer.init, update, epochs, num_minibatches)
