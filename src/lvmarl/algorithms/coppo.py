"""CoPPO's joint actor step (Coordinated PPO, Wu et al. 2021; the paper's Table 1).

For agent m on a joint sample, with r_i = π_i,new(a_i|o_i) / π_i,old(a_i|o_i) every agent's
current ratio and g(x, ε) = clip(x, 1 − ε, 1 + ε):

    s_m = g(Π_{i≠m} r_i, ε₂)            (the other agents' product, clipped; held constant)
    x_m = r_m · s_m
    f_m = min(x_m Â, g(x_m, ε₁) Â)      (the agent's term, clipped again with ε₁)

The product runs over *all* other agents, not only those updated before m: every agent moves at
once. ∇_θ f_m = Â · s_m · r_m ∇_θ log π_m where the unclipped term is the smaller one, and 0
where g(x_m, ε₁) is (x_m > 1 + ε₁ with Â > 0, or x_m < 1 − ε₁ with Â < 0). s_m enters as a
constant (``stop_gradient``): each agent's objective is maximised over its own policy, the others
held fixed. With a shared actor the gradient is the sum over agents of these terms, each through
its own ratio only. Derivation and hyperparameters: docs/algorithms.md.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from lvmarl.algorithms.batching import map_leading
from lvmarl.algorithms.ppo import apply_updates
from lvmarl.algorithms.types import ActorBatch, ActorStep, PolicyApply
from lvmarl.algorithms.weights import other_agents_product


def _agent_means(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean over samples of every agent: [N, B] -> [N]."""
    return (x * mask).sum(-1) / jnp.maximum(mask.sum(-1), 1.0)


def _agent_variances(x: jax.Array, mask: jax.Array) -> jax.Array:
    mean = _agent_means(x, mask)
    return _agent_means((x - mean[:, None]) ** 2, mask)


def _agent_maxima(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.max(jnp.where(mask > 0, x, -jnp.inf), axis=-1)


def _distributions(
    params: Any, apply: PolicyApply, batch: ActorBatch, shared: bool, agent_batch: int
) -> tuple[jax.Array, jax.Array]:
    """Every agent's log-probability of its action and entropy: [N, B] each.

    shared: params has a leading axis of size 1, one network evaluated on all agents' samples
    at once; otherwise [N], agent i's set on agent i's samples.
    """
    if shared:
        flat = jax.tree.map(
            lambda x: x.reshape((-1,) + x.shape[2:]), (batch.obs, batch.action_mask, batch.actions)
        )
        dist = apply(jax.tree.map(lambda x: x[0], params), flat[0], flat[1])
        # [N, B] (or [N, B, L] for chunks of steps)
        shape = batch.advantage.shape
        return dist.log_prob(flat[2]).reshape(shape), dist.entropy().reshape(shape)

    def one(p, obs, mask, actions):
        dist = apply(p, obs, mask)
        return dist.log_prob(actions), dist.entropy()

    return map_leading(one, (params, batch.obs, batch.action_mask, batch.actions), agent_batch)


def coppo_loss(
    params: Any,
    apply: PolicyApply,
    batch: ActorBatch,
    weight: jax.Array,
    *,
    clip: float,
    clip_others: float,
    entropy_coef: float,
    shared: bool,
    agent_batch: int = 0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The negated CoPPO objective of all agents on a joint minibatch.

    params: [P, ...] (P = 1 shared, or N); batch: ActorBatch [N, B] (the N agents on the same B
    joint samples); weight: [N, B], an extra factor outside the min (1 from the scheme).
    Shared: L = −Σ act·w·f / Σ act over all N·B samples − c_ent·H̄ (pooled, as MAPPO's loss).
    Independent: the sum over agents of each agent's own masked means.
    Metrics, [N] by agent: ``policy_loss``, ``entropy``, ``clip_fraction`` (|x_m − 1| > ε₁),
    ``approx_kl``, ``weight_mean``/``weight_max`` (of s_m), ``factor_mean``/``factor_max``
    (of the unclipped Π_{i≠m} r_i), ``adv_variance`` (variance of s_m·Â), over active samples.
    """
    log_prob, entropy = _distributions(params, apply, batch, shared, agent_batch)

    def per_agent(x):
        # chunks of steps [N, B, L] count as N·(B·L) samples; plain samples [N, B] stay as they are
        return x.reshape(x.shape[0], -1)

    log_prob, entropy, weight = per_agent(log_prob), per_agent(entropy), per_agent(weight)
    log_ratio = log_prob - per_agent(batch.old_log_prob)
    ratio = jnp.exp(log_ratio)
    active = per_agent(batch.active)
    others = jax.lax.stop_gradient(other_agents_product(log_ratio, active))
    coordination = jnp.clip(others, 1.0 - clip_others, 1.0 + clip_others)
    joint = ratio * coordination
    advantage = per_agent(batch.advantage)
    term = jnp.minimum(joint * advantage, jnp.clip(joint, 1.0 - clip, 1.0 + clip) * advantage)
    per_agent_loss = -_agent_means(weight * term, active)
    per_agent_entropy = _agent_means(entropy, active)
    if shared:
        total = active.sum()
        policy_loss = -(weight * term * active).sum() / jnp.maximum(total, 1.0)
        mean_entropy = (entropy * active).sum() / jnp.maximum(total, 1.0)
    else:
        policy_loss = per_agent_loss.sum()
        mean_entropy = per_agent_entropy.sum()
    metrics = {
        "policy_loss": per_agent_loss,
        "entropy": per_agent_entropy,
        "clip_fraction": _agent_means((jnp.abs(joint - 1.0) > clip).astype(jnp.float32), active),
        "approx_kl": _agent_means(ratio - 1.0 - log_ratio, active),
        "weight_mean": _agent_means(coordination, active),
        "weight_max": _agent_maxima(coordination, active),
        "factor_mean": _agent_means(others, active),
        "factor_max": _agent_maxima(others, active),
        "adv_variance": _agent_variances(coordination * advantage, active),
    }
    return policy_loss - entropy_coef * mean_entropy, metrics


def make_coppo_step(
    apply: PolicyApply,
    optimizer: optax.GradientTransformation,
    *,
    shared: bool,
    clip: float,
    clip_others: float,
    entropy_coef: float,
    epochs: int,
    num_minibatches: int,
    agent_batch: int = 0,
) -> ActorStep:
    """Build CoPPO's joint step (an ``ActorStep`` over all agents at once): one Adam step of
    every parameter set on one joint minibatch [N, b].

    params / opt_state: [P, ...]; each parameter set has its own global grad-norm clip and Adam
    state (``optimizer`` mapped over P, ``agent_batch`` sets side by side as in
    ``batching.map_leading``). Metrics: those of ``coppo_loss`` and ``grad_norm`` [N]
    (a shared set's norm repeated for every agent).
    """

    def update(params, opt_state, batch: ActorBatch, weight: jax.Array, lr):
        grad_fn = jax.value_and_grad(coppo_loss, has_aux=True)
        (_, metrics), grads = grad_fn(
            params,
            apply,
            batch,
            weight,
            clip=clip,
            clip_others=clip_others,
            entropy_coef=entropy_coef,
            shared=shared,
            agent_batch=agent_batch,
        )
        # per parameter set; a single (shared) set is not vmapped (batch-1 ops are slow on CPU)
        updates, opt_state = map_leading(optimizer.update, (grads, opt_state, params), agent_batch)
        params = apply_updates(params, updates, lr)
        norms = map_leading(optax.tree.norm, (grads,), agent_batch)
        metrics["grad_norm"] = jnp.broadcast_to(norms, batch.advantage.shape[:1])
        return params, opt_state, metrics

    def init(params):
        return map_leading(optimizer.init, (params,), agent_batch)

    return ActorStep(init, update, epochs, num_minibatches)
