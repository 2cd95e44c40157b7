"""CoPPO's double clip (the paper's Table 1): its objective and gradient against values computed
by hand on a small batch of joint samples, and the coordinated scheme's joint minibatches."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.algorithms.coppo import coppo_loss, make_coppo_step
from lvmarl.algorithms.ppo import make_optimizer
from lvmarl.algorithms.schemes import coordinated_update
from lvmarl.algorithms.types import ActorBatch, ActorStep
from lvmarl.algorithms.weights import other_agents_product, other_agents_weight
from lvmarl.networks.distributions import Gaussian

SIGMA = 0.5
EPS1, EPS2 = 0.2, 0.1
ENTROPY_COEF = 0.01
# Every agent's ratio r_i on each of four joint samples, and the advantages.
RATIOS = np.array(
    [
        [1.30, 0.70, 1.00, 1.05],
        [1.20, 0.90, 0.80, 1.00],
        [0.95, 1.50, 1.04, 0.90],
    ]
)
ADVANTAGE = np.array(
    [
        [1.0, -2.0, 0.5, -1.0],
        [-1.5, 1.0, 2.0, 0.3],
        [0.8, 0.5, -1.2, 1.1],
    ]
)
ACTIVE = np.ones((3, 4))
ACTIVE[2, 3] = 0.0  # agent 2 is inactive on sample 3: its ratio counts as 1 for the others
N, B, D = RATIOS.shape + (2,)
MEANS = np.array([[0.1, -0.2], [0.3, 0.0], [-0.1, 0.2]])


def gaussian_apply(params, obs, mask):
    return Gaussian(jnp.broadcast_to(params["mean"], mask.shape), jnp.full(mask.shape, SIGMA), mask)


def log_density(action, mean):
    z = (action - mean) / SIGMA
    return (-0.5 * z**2 - math.log(SIGMA) - 0.5 * math.log(2 * math.pi)).sum(-1)


def problem(shared: bool):
    """Actions drawn at random; ``old_log_prob`` set so that the current policies' ratios are
    exactly RATIOS."""
    rng = np.random.default_rng(0)
    actions = rng.normal(scale=0.7, size=(N, B, D))
    means = np.broadcast_to(MEANS[:1], MEANS.shape) if shared else MEANS
    current = np.stack([log_density(actions[i], means[i]) for i in range(N)])
    batch = ActorBatch(
        obs=jnp.zeros((N, B, 1)),
        action_mask=jnp.ones((N, B, D)),
        actions=jnp.float32(actions),
        old_log_prob=jnp.float32(current - np.log(RATIOS)),
        advantage=jnp.float32(ADVANTAGE),
        active=jnp.float32(ACTIVE),
    )
    params = {"mean": jnp.float32(MEANS[:1] if shared else MEANS)}
    return params, batch, actions, means


def by_hand():
    """Per agent and sample, with plain scalar arithmetic: the clipped product of the *other*
    agents' ratios s, x = r·s, the term f = min(x Â, clip(x, 1±ε₁) Â), and whether the gradient
    flows (the unclipped term is the smaller one, or x is inside the clip range)."""
    s = np.zeros((N, B))
    f = np.zeros((N, B))
    flows = np.zeros((N, B))
    for m in range(N):
        for b in range(B):
            others = math.prod(RATIOS[i, b] if ACTIVE[i, b] else 1.0 for i in range(N) if i != m)
            s[m, b] = min(max(others, 1 - EPS2), 1 + EPS2)
            x = RATIOS[m, b] * s[m, b]
            a = ADVANTAGE[m, b]
            f[m, b] = min(x * a, min(max(x, 1 - EPS1), 1 + EPS1) * a)
            flows[m, b] = not ((a > 0 and x > 1 + EPS1) or (a < 0 and x < 1 - EPS1))
    return s, f, flows


def test_the_hand_table():
    """A few entries worked out on paper."""
    s, f, flows = by_hand()
    # agent 0, sample 0: others 1.2·0.95 = 1.14 -> 1.1; x = 1.43 > 1.2 with Â = 1: clipped at 1.2
    assert s[0, 0] == pytest.approx(1.1) and f[0, 0] == pytest.approx(1.2) and not flows[0, 0]
    # agent 1, sample 2: others 1.0·1.04 = 1.04 (inside); x = 0.832 with Â = 2: 1.664, flows
    assert s[1, 2] == pytest.approx(1.04) and f[1, 2] == pytest.approx(1.664) and flows[1, 2]
    # agent 2, sample 1: others 0.7·0.9 = 0.63 -> 0.9; x = 1.35 with Â = 0.5: clipped at 0.6
    assert s[2, 1] == pytest.approx(0.9) and f[2, 1] == pytest.approx(0.6) and not flows[2, 1]
    # agent 0, sample 3: agent 2 is inactive there, so others = r_1 = 1.0; x = 1.05, Â = −1
    assert s[0, 3] == pytest.approx(1.0) and f[0, 3] == pytest.approx(-1.05) and flows[0, 3]
    # agent 1, sample 1: others 0.7·1.5 = 1.05; x = 0.945 with Â = 1: 0.945, flows
    assert f[1, 1] == pytest.approx(0.945) and flows[1, 1]
    # agent 0, sample 1: others 0.9·1.5 = 1.35 -> 1.1; x = 0.77 < 0.8 with Â = −2: clipped at −1.6
    assert f[0, 1] == pytest.approx(-1.6) and not flows[0, 1]


def test_other_agents_weight():
    log_ratio = jnp.float32(np.log(RATIOS))
    product = np.asarray(other_agents_product(log_ratio, jnp.float32(ACTIVE)))
    s, _, _ = by_hand()
    np.testing.assert_allclose(product[0, 0], 1.2 * 0.95, rtol=1e-6)
    np.testing.assert_allclose(product[0, 3], 1.0, rtol=1e-6)  # agent 2 inactive
    weight = other_agents_weight(log_ratio, jnp.float32(ACTIVE), EPS2)
    np.testing.assert_allclose(weight, s, rtol=1e-6)


def loss(params, batch, shared):
    return coppo_loss(
        params,
        gaussian_apply,
        batch,
        jnp.ones((N, B)),
        clip=EPS1,
        clip_others=EPS2,
        entropy_coef=ENTROPY_COEF,
        shared=shared,
    )


def entropy_per_agent() -> float:
    return D * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(SIGMA))


@pytest.mark.parametrize("shared", [False, True])
def test_coppo_objective_by_hand(shared):
    params, batch, _, _ = problem(shared)
    value, metrics = jax.jit(functools.partial(loss, shared=shared))(params, batch)
    s, f, _ = by_hand()
    per_agent = np.array([f[m][ACTIVE[m] > 0].mean() for m in range(N)])
    if shared:  # one network: the mean over every active (agent, sample)
        expected = -f[ACTIVE > 0].mean()
        entropy = entropy_per_agent()
    else:  # the sum of each agent's own objective
        expected = -per_agent.sum()
        entropy = N * entropy_per_agent()
    np.testing.assert_allclose(value, expected - ENTROPY_COEF * entropy, rtol=1e-5)
    np.testing.assert_allclose(metrics["policy_loss"], -per_agent, rtol=1e-5)
    for m in range(N):
        live = ACTIVE[m] > 0
        np.testing.assert_allclose(metrics["weight_mean"][m], s[m][live].mean(), rtol=1e-5)
        np.testing.assert_allclose(metrics["weight_max"][m], s[m][live].max(), rtol=1e-5)
        np.testing.assert_allclose(
            metrics["adv_variance"][m], (s[m] * ADVANTAGE[m])[live].var(), rtol=1e-4
        )
    # agent 2's factor metrics skip its inactive sample 3; its unclipped others' product on
    # sample 1 is 0.63
    assert metrics["factor_max"][2] == pytest.approx(max(1.2 * 1.3, 0.63, 0.8), rel=1e-5)


@pytest.mark.parametrize("shared", [False, True])
def test_coppo_gradient_by_hand(shared):
    """∂L/∂μ = −Σ act·Â·s·r·[flows]·(a − μ)/σ² / n, the other agents' product held constant; the
    Gaussian's entropy does not depend on its mean."""
    params, batch, actions, means = problem(shared)
    grads = jax.jit(jax.grad(lambda p: loss(p, batch, shared)[0]))(params)["mean"]
    s, _, flows = by_hand()
    coefficient = ACTIVE * ADVANTAGE * s * RATIOS * flows  # [N, B]
    score = (actions - means[:, None, :]) / SIGMA**2  # ∇_μ log π, [N, B, D]
    per_sample = coefficient[..., None] * score
    if shared:
        expected = -per_sample.sum((0, 1)) / ACTIVE.sum()
        expected = expected[None]
    else:
        expected = -per_sample.sum(1) / ACTIVE.sum(1, keepdims=True)
    assert np.abs(expected).max() > 0.1  # some terms flow
    np.testing.assert_allclose(grads, expected, rtol=1e-4, atol=1e-6)


def test_coppo_step_moves_every_agent_with_its_own_optimizer_state():
    params, batch, _, _ = problem(shared=False)
    optimizer = make_optimizer(10.0, 1e-5)
    step = make_coppo_step(
        gaussian_apply,
        optimizer,
        shared=False,
        clip=EPS1,
        clip_others=EPS2,
        entropy_coef=ENTROPY_COEF,
        epochs=1,
        num_minibatches=1,
    )
    opt_state = step.init(params)
    new_params, new_opt, metrics = jax.jit(step.update)(
        params, opt_state, batch, jnp.ones((N, B)), 1e-2
    )
    assert metrics["grad_norm"].shape == (N,)
    assert np.all(np.asarray(new_params["mean"]) != MEANS)
    counts = [x for x in jax.tree.leaves(new_opt) if x.dtype == np.int32]
    assert all(c.shape == (N,) and np.all(c == 1) for c in counts)


def test_coordinated_update_uses_joint_minibatches():
    """2 epochs × 2 minibatches: four joint steps, each given all agents on the same samples."""
    num_agents, size, calls = 3, 8, 4
    ids = np.stack(np.meshgrid(np.arange(num_agents), np.arange(size), indexing="ij"), -1)
    data = ActorBatch(
        obs=jnp.float32(ids),
        action_mask=jnp.ones((num_agents, size, 1)),
        actions=jnp.zeros((num_agents, size, 1)),
        old_log_prob=jnp.zeros((num_agents, size)),
        advantage=jnp.float32(np.random.default_rng(0).normal(size=(num_agents, size))),
        active=jnp.ones((num_agents, size)),
    )

    def init(params):
        return {"count": jnp.zeros((), jnp.int32), "ids": jnp.zeros((calls, num_agents, 4, 2))}

    def update(params, opt_state, batch, weight, lr):
        k = opt_state["count"]
        metrics = {"weight_mean": weight.mean(-1), "weight_max": weight.max(-1)}
        opt_state = {"count": k + 1, "ids": opt_state["ids"].at[k].set(batch.obs)}
        return params, opt_state, metrics

    step = ActorStep(init, update, epochs=2, num_minibatches=2)
    _, opt_state, metrics = jax.jit(functools.partial(coordinated_update, step))(
        {"w": jnp.zeros(1)}, init(None), data, jax.random.PRNGKey(0), 0.1
    )
    assert int(opt_state["count"]) == calls
    seen = np.asarray(opt_state["ids"])  # [calls, N, b, 2]
    for call in range(calls):
        np.testing.assert_array_equal(seen[call, :, :, 0].T, np.tile(np.arange(num_agents), (4, 1)))
        for agent in range(1, num_agents):  # every agent on the same joint samples
            np.testing.assert_array_equal(seen[call, agent, :, 1], seen[call, 0, :, 1])
    for epoch in range(2):
        samples = seen[2 * epoch : 2 * epoch + 2, 0, :, 1].reshape(-1)
        np.testing.assert_array_equal(np.sort(samples), np.arange(size))
    # every agent at once: the metrics are by agent only, with no update order
    assert metrics.scalars == {} and metrics.by_position == {}
    np.testing.assert_array_equal(metrics.by_agent["weight_mean"], np.ones(num_agents))
