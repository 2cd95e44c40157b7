"""Availability masks and active masks wherever a policy is evaluated.

- An unavailable action is never sampled nor chosen by the deterministic policy, has
  probability 0, and its logit gets no gradient from the PPO loss or the TRPO surrogate, even
  when the network would strongly prefer it.
- A dead (inactive) agent's samples contribute nothing to the policy loss, the entropy, the
  advantage normalization or the factor's statistics: every quantity equals the one computed
  on the batch with those samples removed by hand.

Everything here is environment-free, with tiny networks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.algorithms.ppo import make_optimizer, make_ppo_step, ppo_loss
from lvmarl.algorithms.schemes import sequential_update, train_passes
from lvmarl.algorithms.trpo import trpo_surrogate
from lvmarl.algorithms.types import ActorBatch, normalize_advantages
from lvmarl.algorithms.weights import previous_agents_weight
from lvmarl.envs.base import Observation
from lvmarl.networks.distributions import Categorical
from lvmarl.networks.mlp import Actor
from lvmarl.rollout.jax_rollout import act

A = 6  # actions
D = 5  # observation size
B = 64  # samples
UNAVAILABLE_EVERYWHERE = 5  # an action no sample may take
ACTOR = Actor(hidden=(8,), action_dim=A, discrete=True)


def policy(params, obs, mask):
    return ACTOR.apply({"params": params}, obs, mask)


def random_masks(key, shape):
    """Availability [..., A]: random, action 5 never available, action 4 (stop) always."""
    mask = jax.random.bernoulli(key, 0.5, shape + (A,)).astype(jnp.float32)
    mask = mask.at[..., UNAVAILABLE_EVERYWHERE].set(0.0)
    return mask.at[..., 4].set(1.0)


def init_params(key, favour_unavailable: bool = False):
    params = ACTOR.init(key, jnp.zeros((D,)), jnp.ones((A,)))["params"]
    if favour_unavailable:
        # Unmasked, the policy would pick action 5 with probability ~1.
        bias = params["head"]["bias"].at[UNAVAILABLE_EVERYWHERE].set(50.0)
        params = {**params, "head": {**params["head"], "bias": bias}}
    return params


def make_batch(key, active=None):
    k_obs, k_mask, k_act, k_adv, k_old = jax.random.split(key, 5)
    mask = random_masks(k_mask, (B,))
    logits = jnp.where(mask > 0, 0.0, -jnp.inf)
    actions = jax.random.categorical(k_act, logits)[:, None].astype(jnp.float32)
    return ActorBatch(
        obs=jax.random.normal(k_obs, (B, D)),
        action_mask=mask,
        actions=actions,
        old_log_prob=-1.0 + 0.3 * jax.random.normal(k_old, (B,)),
        advantage=jax.random.normal(k_adv, (B,)),
        active=jnp.ones((B,)) if active is None else active,
    )


def take(batch, index):
    return jax.tree.map(lambda x: x[index], batch)


# -- availability ---------------------------------------------------------------------------


def test_unavailable_actions_are_never_sampled_nor_chosen():
    key = jax.random.PRNGKey(0)
    n, e = 3, 512
    params = init_params(key, favour_unavailable=True)
    agent_params = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), params)
    mask = random_masks(jax.random.PRNGKey(1), (e, n))
    observation = Observation(
        obs=jax.random.normal(jax.random.PRNGKey(2), (e, n, D)),
        global_state=jnp.zeros((e, 1)),
        action_mask=mask,
        active=jnp.ones((e, n)),
    )
    for deterministic in (False, True):
        actions, log_prob = act(policy, agent_params, observation, key, deterministic)
        index = np.asarray(actions[..., 0]).astype(int)
        chosen = np.take_along_axis(np.asarray(mask), index[..., None], axis=-1)[..., 0]
        assert np.all(chosen == 1.0), f"deterministic={deterministic}: an unavailable action"
        assert np.all(np.isfinite(np.asarray(log_prob)))
    dist = policy(params, observation.obs, mask)
    probs = np.asarray(dist.probs())
    assert np.all(probs[np.asarray(mask) == 0] == 0.0)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
    # Without the mask the network would have chosen action 5 everywhere.
    unmasked = policy(params, observation.obs, jnp.ones_like(mask)).mode()
    assert np.all(np.asarray(unmasked) == UNAVAILABLE_EVERYWHERE)


def logits_policy(params, obs, mask):
    """A 'network' whose parameters are the logits themselves [B, A]."""
    del obs
    return Categorical.from_logits(params, mask)


def test_unavailable_logits_get_no_gradient_from_the_losses():
    batch = make_batch(jax.random.PRNGKey(3))
    logits = 3.0 * jax.random.normal(jax.random.PRNGKey(4), (B, A))
    weight = jnp.linspace(0.5, 1.5, B)

    def loss(params):
        return ppo_loss(params, logits_policy, batch, weight, 0.2, 0.01)[0]

    def surrogate(params):
        return trpo_surrogate(params, logits_policy, batch, weight)

    unavailable = np.asarray(batch.action_mask) == 0
    for fn in (loss, surrogate):
        grad = np.asarray(jax.grad(fn)(logits))
        assert np.all(grad[unavailable] == 0.0)
        assert np.any(grad[~unavailable] != 0.0)
        # ... and whatever the unavailable logits hold, the loss is the same.
        moved = jnp.where(batch.action_mask > 0, logits, 40.0)
        np.testing.assert_allclose(fn(moved), fn(logits), rtol=1e-6)


def test_actor_parameters_of_an_unavailable_action_get_no_gradient():
    batch = make_batch(jax.random.PRNGKey(5))
    params = init_params(jax.random.PRNGKey(6), favour_unavailable=True)
    grads = jax.grad(lambda p: ppo_loss(p, policy, batch, jnp.ones((B,)), 0.2, 0.01)[0])(params)
    head = grads["head"]
    assert head["bias"][UNAVAILABLE_EVERYWHERE] == 0.0
    assert np.all(np.asarray(head["kernel"][:, UNAVAILABLE_EVERYWHERE]) == 0.0)
    assert np.any(np.asarray(head["kernel"]) != 0.0)


# -- active masks ---------------------------------------------------------------------------


def dead_and_alive(key):
    """A batch where a third of the samples are inactive and hold other data (huge advantages,
    other observations and log-probs), and the indices of the active ones."""
    active = (jnp.arange(B) % 3 != 0).astype(jnp.float32)
    batch = make_batch(key, active)
    other = make_batch(jax.random.PRNGKey(99))
    dead = (active == 0)[:, None]
    batch = batch._replace(
        obs=jnp.where(dead, 10.0 * other.obs, batch.obs),
        advantage=jnp.where(active > 0, batch.advantage, 1e3 * other.advantage),
        old_log_prob=jnp.where(active > 0, batch.old_log_prob, 2.0 * other.old_log_prob),
    )
    return batch, np.flatnonzero(np.asarray(active))


def test_dead_samples_do_not_count_in_the_loss_entropy_and_gradient():
    batch, alive = dead_and_alive(jax.random.PRNGKey(7))
    removed = take(batch, alive)
    params = init_params(jax.random.PRNGKey(8))
    weight = jnp.linspace(0.5, 1.5, B)
    fn = jax.value_and_grad(ppo_loss, has_aux=True)
    (loss, metrics), grads = fn(params, policy, batch, weight, 0.2, 0.01)
    (loss_r, metrics_r), grads_r = fn(params, policy, removed, weight[alive], 0.2, 0.01)
    np.testing.assert_allclose(loss, loss_r, rtol=1e-5)
    for name in ("policy_loss", "entropy", "clip_fraction", "approx_kl"):
        np.testing.assert_allclose(metrics[name], metrics_r[name], rtol=1e-5, err_msg=name)
    for g, g_r in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_r), strict=True):
        np.testing.assert_allclose(g, g_r, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(
        trpo_surrogate(params, policy, batch, weight),
        trpo_surrogate(params, policy, removed, weight[alive]),
        rtol=1e-5,
    )


def test_dead_samples_do_not_count_in_advantage_normalization():
    batch, alive = dead_and_alive(jax.random.PRNGKey(9))
    normalized = normalize_advantages(batch.advantage, batch.active)
    by_hand = normalize_advantages(batch.advantage[alive], jnp.ones((alive.size,)))
    np.testing.assert_allclose(normalized[alive], by_hand, rtol=1e-5, atol=1e-6)
    # Over several agents at once (the FP state type): the same, pooled.
    pooled = jnp.stack([batch.advantage, 2.0 * batch.advantage])
    pooled_active = jnp.stack([batch.active, jnp.ones((B,))])
    keep = np.asarray(pooled_active) > 0
    np.testing.assert_allclose(
        np.asarray(normalize_advantages(pooled, pooled_active))[keep],
        normalize_advantages(pooled[keep], jnp.ones((keep.sum(),))),
        rtol=1e-5,
        atol=1e-6,
    )


def test_sequential_update_ignores_a_dead_agents_samples():
    """Two agents in the fixed order 0, 1; agent 1 is dead on a third of the samples. Its step,
    its metrics and the factor statistics at its position equal those computed by hand on the
    batch with its dead samples removed."""
    optimizer = make_optimizer(10.0, 1e-5)
    step = make_ppo_step(
        policy, optimizer, clip=0.2, entropy_coef=0.01, epochs=2, num_minibatches=1
    )
    agent0 = make_batch(jax.random.PRNGKey(10))
    agent1, alive = dead_and_alive(jax.random.PRNGKey(11))
    data = jax.tree.map(lambda a, b: jnp.stack([a, b]), agent0, agent1)
    params = jax.tree.map(
        lambda a, b: jnp.stack([a, b]),
        init_params(jax.random.PRNGKey(12)),
        init_params(jax.random.PRNGKey(13)),
    )
    opt_state = jax.vmap(optimizer.init)(params)
    key = jax.random.PRNGKey(14)
    lr = jnp.float32(5e-4)
    new_params, _, metrics = sequential_update(
        step, policy, "clipped", params, opt_state, data, jnp.arange(2), key, lr
    )

    # By hand: agent 0's ratio on every sample makes the factor; agent 1 trains on its live
    # samples only, with its advantages normalized over them.
    params0 = jax.tree.map(lambda x: x[0], new_params)
    new_log_prob0 = policy(params0, agent0.obs, agent0.action_mask).log_prob(agent0.actions)
    factor = jnp.exp(new_log_prob0 - agent0.old_log_prob)
    weight = previous_agents_weight(factor, "clipped")
    removed = take(agent1, alive)
    removed = removed._replace(advantage=normalize_advantages(removed.advantage, removed.active))
    params1, _, metrics1 = train_passes(
        step,
        jax.tree.map(lambda x: x[1], params),
        jax.tree.map(lambda x: x[1], opt_state),
        removed,
        weight[alive],
        jax.random.split(key, 2)[1],
        lr,
    )
    for got, want in zip(
        jax.tree.leaves(jax.tree.map(lambda x: x[1], new_params)),
        jax.tree.leaves(params1),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # the order is 0, 1: position 1 is agent 1
    filed = {**metrics.by_position, **metrics.by_agent}
    for name in ("policy_loss", "entropy", "approx_kl", "adv_variance"):
        np.testing.assert_allclose(filed[name][1], metrics1[name], rtol=1e-4, err_msg=name)
    np.testing.assert_allclose(filed["factor_mean"][1], factor[alive].mean(), rtol=1e-5)
    np.testing.assert_allclose(filed["factor_max"][1], factor[alive].max(), rtol=1e-5)
    np.testing.assert_allclose(filed["weight_mean"][1], weight[alive].mean(), rtol=1e-5)
    np.testing.assert_allclose(filed["weight_max"][1], weight[alive].max(), rtol=1e-5)
