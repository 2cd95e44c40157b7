"""The sequential update's factor bookkeeping (docs/algorithms.md, "The actor step and the update
schemes"), first with a fake deterministic ``ActorStep`` whose ratios are known exactly, then with
the real PPO step on a tiny actor; the thresholds c of min(M, c); the interleaved scheme of a shared
actor (docs/algorithms.md, "The factor in the interleaved scheme")."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.algorithms.metrics import REDUCTIONS
from lvmarl.algorithms.ppo import make_optimizer, make_ppo_step
from lvmarl.algorithms.schemes import interleaved_update, sequential_update, simultaneous_update
from lvmarl.algorithms.types import ActorBatch, ActorStep, masked_variance
from lvmarl.networks.distributions import Gaussian
from lvmarl.networks.mlp import Actor

SIGMA = 0.5
N, B, D = 3, 6, 3
ORDER = np.array([2, 0, 1])  # positions differ from agent ids

# The ratio r_i = π_new/π_old that each agent's (fake) update produces on each sample, chosen so
# that the weights are easy to follow. Order 2, 0, 1: position 1 sees r_2, position 2 sees r_2·r_0.
RATIOS = np.array(
    [
        # sample: 0     1    2    3    4     5
        [0.4, 3.0, 1.2, 0.7, 5.0, 1.0],  # agent 0 (position 1)
        [1.3, 0.2, 2.0, 0.9, 1.1, 1.0],  # agent 1 (position 2, last: its ratio enters nothing)
        [2.0, 0.5, 1.5, 0.9, 10.0, 1.0],  # agent 2 (position 0)
    ]
)
# sample 0: r_2 = 2, r_0 = 0.4: M = 0.8 at position 2, so min(M, 1) = 0.8 but Π min(r, 1) = 0.4.
# sample 1: M = 1.5 at position 2, min(M, 1) = 1. Sample 2: M = 1.5 then 1.8, both clipped to 1.
# sample 4 is inactive for agents 0 and 1: its large factors must not reach the masked metrics.
ACTIVE = np.ones((N, B))
ACTIVE[0, 4] = ACTIVE[1, 4] = 0.0
DIM_MASK = np.ones((N, B, D))
DIM_MASK[1, :, 2] = 0.0  # agent 1 has a padded action dimension
MEAN0 = np.array([[0.1, -0.2, 0.3], [0.0, 0.5, 0.0], [-0.3, 0.2, 0.1]])
DELTA = np.zeros((N, D))
DELTA[:, 0] = [0.25, -0.4, 0.3]  # each agent's update shifts the mean of dimension 0


def gaussian_log_prob(action, mean, mask):
    """float64: Σ_d mask·log N(a_d | mean_d, SIGMA)."""
    z = (action - mean) / SIGMA
    return (mask * (-0.5 * z**2 - np.log(SIGMA) - 0.5 * np.log(2 * np.pi))).sum(-1)


def fake_problem(seed: int = 0):
    """Actions chosen so that shifting agent i's mean by DELTA[i] gives exactly RATIOS[i]:
    log r = (2δ(a − m) − δ²) / (2σ²) on dimension 0, solved for a."""
    rng = np.random.default_rng(seed)
    actions = rng.normal(size=(N, B, D))
    actions[1, :, 2] = 123.0  # garbage on the padded dimension
    for i in range(N):
        delta = DELTA[i, 0]
        actions[i, :, 0] = MEAN0[i, 0] + (2 * SIGMA**2 * np.log(RATIOS[i]) + delta**2) / (2 * delta)
    old_log_prob = np.stack(
        [gaussian_log_prob(actions[i], MEAN0[i], DIM_MASK[i]) for i in range(N)]
    )
    new_log_prob = np.stack(
        [gaussian_log_prob(actions[i], MEAN0[i] + DELTA[i], DIM_MASK[i]) for i in range(N)]
    )
    np.testing.assert_allclose(np.exp(new_log_prob - old_log_prob), RATIOS, rtol=1e-9)
    advantage = rng.normal(size=(N, B)) * 3.0 + 1.0
    data = ActorBatch(
        obs=jnp.zeros((N, B, 1)),
        action_mask=jnp.float32(DIM_MASK),
        actions=jnp.float32(actions),
        old_log_prob=jnp.float32(old_log_prob),
        advantage=jnp.float32(advantage),
        active=jnp.float32(ACTIVE),
    )
    params = {"mean": jnp.float32(MEAN0), "delta": jnp.float32(DELTA)}
    opt_state = {"count": jnp.zeros((N,), jnp.int32)}
    return params, opt_state, data


def fake_apply(params, obs, mask):
    mean = jnp.broadcast_to(params["mean"], mask.shape)
    return Gaussian(mean, jnp.full(mask.shape, SIGMA), mask)


def fake_update(params, opt_state, batch, weight, lr):
    """Shifts the mean by the agent's own ``delta``; reports what it was given."""
    new_params = {"mean": params["mean"] + params["delta"], "delta": params["delta"]}
    metrics = {
        "weight_seen": weight,
        "advantage_seen": batch.advantage,
        "lr_seen": lr,
        "adv_variance": masked_variance(weight * batch.advantage, batch.active),
    }
    return new_params, {"count": opt_state["count"] + 1}, metrics


def fake_update_scalar_metrics(params, opt_state, batch, weight, lr):
    """The same step reporting scalars only, as real steps do (a shared step's metrics are
    broadcast to every agent)."""
    new_params, new_opt, _ = fake_update(params, opt_state, batch, weight, lr)
    metrics = {"weight_sum": weight.sum(), "batch_size": jnp.float32(weight.shape[0])}
    return new_params, new_opt, metrics


# one pass in one minibatch, so the scheme calls each update once per agent
fake_step = ActorStep(lambda params: {"count": 0}, fake_update)
fake_step_scalar_metrics = ActorStep(lambda params: {"count": 0}, fake_update_scalar_metrics)


def expected_factors() -> np.ndarray:
    """The unclipped running product M at each position: [N positions, B]."""
    factors = np.ones((N, B))
    for position in range(1, N):
        factors[position] = factors[position - 1] * RATIOS[ORDER[position - 1]]
    return factors


def expected_weight(factor: np.ndarray, kind: str) -> np.ndarray:
    return {"none": np.ones_like(factor), "raw": factor, "clipped": np.minimum(factor, 1.0)}[kind]


@functools.cache
def run_fake(kind: str):
    params, opt_state, data = fake_problem()
    update = jax.jit(functools.partial(sequential_update, fake_step, fake_apply, kind))
    out = update(params, opt_state, data, jnp.asarray(ORDER), jax.random.PRNGKey(0), 0.25)
    return jax.device_get(out)


def test_expected_factors_by_hand():
    """The hand values the fake test relies on (position 0 is always 1)."""
    factors = expected_factors()
    np.testing.assert_allclose(factors[1], [2.0, 0.5, 1.5, 0.9, 10.0, 1.0])
    np.testing.assert_allclose(factors[2], [0.8, 1.5, 1.8, 0.63, 50.0, 1.0])
    # the clipped weight is min(Π r, 1), which is not Π min(r, 1) on samples 0 and 1
    clipped = np.minimum(factors[2], 1.0)
    product_of_clipped = np.minimum(RATIOS[2], 1.0) * np.minimum(RATIOS[0], 1.0)
    np.testing.assert_allclose(clipped[:4], [0.8, 1.0, 1.0, 0.63])
    np.testing.assert_allclose(product_of_clipped[:4], [0.4, 0.5, 1.0, 0.63])


@pytest.mark.parametrize("kind", ["clipped", "raw", "none"])
def test_sequential_weights_by_position(kind):
    _, _, metrics = run_fake(kind)
    factors = expected_factors()
    weights = expected_weight(factors, kind)
    np.testing.assert_array_equal(metrics.by_position["order"], ORDER)
    np.testing.assert_array_equal(
        metrics.by_position["weight_seen"][0], np.ones(B)
    )  # position 0: weight 1
    np.testing.assert_allclose(metrics.by_position["weight_seen"], weights, rtol=1e-4)
    for position, agent in enumerate(ORDER):
        active = ACTIVE[agent] == 1
        np.testing.assert_allclose(
            metrics.by_position["weight_mean"][position],
            weights[position][active].mean(),
            rtol=1e-4,
        )
        np.testing.assert_allclose(
            metrics.by_position["weight_max"][position], weights[position][active].max(), rtol=1e-4
        )
        # the stored factor is the unclipped product, whatever the weight kind
        np.testing.assert_allclose(
            metrics.by_position["factor_mean"][position],
            factors[position][active].mean(),
            rtol=1e-4,
        )
        np.testing.assert_allclose(
            metrics.by_position["factor_max"][position], factors[position][active].max(), rtol=1e-4
        )
    if kind == "clipped":
        assert metrics.by_position["factor_max"][2] == pytest.approx(
            1.8, rel=1e-4
        )  # sample 4 is inactive
        assert metrics.by_position["weight_max"][2] == pytest.approx(1.0, rel=1e-6)
        assert metrics.by_position["weight_seen"][2][0] == pytest.approx(0.8, rel=1e-4)


def test_sequential_advantages_normalized_per_agent_over_active_samples():
    _, _, data = fake_problem()
    _, _, metrics = run_fake("clipped")
    raw = np.asarray(data.advantage, np.float64)
    for position, agent in enumerate(ORDER):
        live = raw[agent][ACTIVE[agent] == 1]
        expected = (raw[agent] - live.mean()) / (live.std() + 1e-5)
        np.testing.assert_allclose(
            metrics.by_position["advantage_seen"][position], expected, rtol=1e-4
        )
        # the position's diagnostic is the variance of w·Â over the agent's active samples
        w = expected_weight(expected_factors(), "clipped")[position]
        active = ACTIVE[agent] == 1
        np.testing.assert_allclose(
            metrics.by_position["adv_variance"][position], (w * expected)[active].var(), rtol=1e-4
        )
    np.testing.assert_allclose(metrics.by_position["lr_seen"], 0.25)


def test_sequential_updates_each_agent_once_in_place():
    params, opt_state, metrics = run_fake("raw")
    np.testing.assert_allclose(params["mean"], MEAN0 + DELTA, rtol=1e-6)
    np.testing.assert_array_equal(opt_state["count"], np.ones(N))


def test_simultaneous_update_weight_one_and_per_agent_normalization():
    params, opt_state, data = fake_problem()
    update = jax.jit(functools.partial(simultaneous_update, fake_step, False, 0))
    new_params, new_opt, metrics = jax.device_get(
        update(params, opt_state, data, jax.random.PRNGKey(0), 0.1)
    )
    np.testing.assert_array_equal(metrics.by_position["weight_seen"], np.ones((N, B)))
    np.testing.assert_array_equal(metrics.by_position["order"], np.arange(N))
    np.testing.assert_allclose(new_params["mean"], MEAN0 + DELTA, rtol=1e-6)
    np.testing.assert_array_equal(new_opt["count"], np.ones(N))
    raw = np.asarray(data.advantage, np.float64)
    for agent in range(N):
        live = raw[agent][ACTIVE[agent] == 1]
        expected = (raw[agent] - live.mean()) / (live.std() + 1e-5)
        np.testing.assert_allclose(
            metrics.by_position["advantage_seen"][agent], expected, rtol=1e-4
        )

    # shared: one parameter set, one step on all agents' samples pooled
    shared_params = jax.tree.map(lambda x: x[:1], params)
    shared_opt = jax.tree.map(lambda x: x[:1], opt_state)
    update = jax.jit(functools.partial(simultaneous_update, fake_step_scalar_metrics, True, 0))
    new_params, new_opt, metrics = jax.device_get(
        update(shared_params, shared_opt, data, jax.random.PRNGKey(0), 0.1)
    )
    np.testing.assert_allclose(new_params["mean"], MEAN0[:1] + DELTA[:1], rtol=1e-6)
    np.testing.assert_array_equal(new_opt["count"], [1])
    np.testing.assert_array_equal(metrics.by_position["batch_size"], np.full(N, N * B))
    np.testing.assert_array_equal(metrics.by_position["weight_sum"], np.full(N, N * B))
    # no previous agent, so no weight or factor metrics (rather than columns of ones)
    assert not {"weight_mean", "weight_max", "factor_mean", "factor_max"} & set(metrics.by_position)


# -- the real PPO step ----------------------------------------------------------------------

PPO_B, OBS_DIM = 64, 4
TINY_ACTOR = Actor(hidden=(8,), action_dim=2, discrete=False)


def ppo_apply(params, obs, mask):
    return TINY_ACTOR.apply({"params": params}, obs, mask)


def ppo_problem(seed: int = 0):
    """Two agents with their own tiny actors; actions drawn from the current policies, so
    ``old_log_prob`` is the rollout policy's and every ratio starts at 1."""
    rng = np.random.default_rng(seed)
    obs = jnp.float32(rng.normal(size=(2, PPO_B, OBS_DIM)))
    mask = jnp.ones((2, PPO_B, 2))
    keys = jax.random.split(jax.random.PRNGKey(seed), 2)
    params = jax.vmap(lambda k: TINY_ACTOR.init(k, obs[0], mask[0])["params"])(keys)
    actions = jnp.float32(rng.normal(scale=0.4, size=(2, PPO_B, 2)))
    old_log_prob = jax.vmap(lambda p, o, m, a: ppo_apply(p, o, m).log_prob(a))(
        params, obs, mask, actions
    )
    advantage = jnp.float32(rng.normal(size=(2, PPO_B)))
    data = ActorBatch(obs, mask, actions, old_log_prob, advantage, jnp.ones((2, PPO_B)))
    return params, data


OPTIMIZER = make_optimizer(10.0, 1e-5)
PPO_STEP = make_ppo_step(
    ppo_apply, OPTIMIZER, clip=0.2, entropy_coef=0.01, epochs=3, num_minibatches=2
)


@functools.cache
def ppo_update(kind: str):
    return jax.jit(functools.partial(sequential_update, PPO_STEP, ppo_apply, kind))


def run_ppo(kind: str, data: ActorBatch, params):
    opt_state = jax.vmap(OPTIMIZER.init)(params)
    out = ppo_update(kind)(
        params, opt_state, data, jnp.array([0, 1]), jax.random.PRNGKey(1), jnp.float32(5e-3)
    )
    return jax.device_get(out)


def leaves_of_agent(params, agent: int) -> list[np.ndarray]:
    return [np.asarray(x[agent]) for x in jax.tree.leaves(params)]


def test_ppo_happo_and_clip_happo_differ_when_a_factor_exceeds_one():
    params, data = ppo_problem()
    raw_params, _, raw_metrics = run_ppo("raw", data, params)
    clip_params, _, clip_metrics = run_ppo("clipped", data, params)
    # agent 0 (position 0) trains with weight 1 either way
    for a, b in zip(leaves_of_agent(raw_params, 0), leaves_of_agent(clip_params, 0), strict=True):
        np.testing.assert_array_equal(a, b)
    assert (
        raw_metrics.by_position["factor_max"][1] > 1.0
    )  # agent 0's update raised some ratios above 1
    np.testing.assert_array_equal(
        raw_metrics.by_position["factor_max"], clip_metrics.by_position["factor_max"]
    )
    assert raw_metrics.by_position["weight_max"][1] > 1.0
    assert clip_metrics.by_position["weight_max"][1] == 1.0
    differs = [
        not np.array_equal(a, b)
        for a, b in zip(
            leaves_of_agent(raw_params, 1), leaves_of_agent(clip_params, 1), strict=True
        )
    ]
    assert any(differs)
    # and agent 1 really moved
    moved = [
        not np.array_equal(a, b)
        for a, b in zip(leaves_of_agent(params, 1), leaves_of_agent(clip_params, 1), strict=True)
    ]
    assert any(moved)


def test_ppo_happo_and_clip_happo_identical_when_every_factor_at_most_one():
    params, data = ppo_problem()
    # agent 0's buffer log-probs raised by 2: its ratios start at e^-2 and stay far below 1
    old = data.old_log_prob.at[0].add(2.0)
    data = data._replace(old_log_prob=old)
    raw_params, _, raw_metrics = run_ppo("raw", data, params)
    clip_params, _, clip_metrics = run_ppo("clipped", data, params)
    assert raw_metrics.by_position["factor_max"][1] <= 1.0
    np.testing.assert_array_equal(
        raw_metrics.by_position["weight_mean"], clip_metrics.by_position["weight_mean"]
    )
    for agent in (0, 1):
        for a, b in zip(
            leaves_of_agent(raw_params, agent), leaves_of_agent(clip_params, agent), strict=True
        ):
            np.testing.assert_array_equal(a, b)
    moved = [
        not np.array_equal(a, b)
        for a, b in zip(leaves_of_agent(params, 1), leaves_of_agent(raw_params, 1), strict=True)
    ]
    assert any(moved)


# -- thresholds c of min(M, c) ----------------------------------------------------------------


def test_weight_clip_one_is_clip_happo_and_a_huge_one_is_happo():
    """min(M, 1) through the threshold path is bit-identical to the default clipped weight, and
    min(M, c) with c above every factor is bit-identical to HAPPO's raw M."""
    params, data = ppo_problem()
    opt_state = jax.vmap(OPTIMIZER.init)(params)
    args = (params, opt_state, data, jnp.array([0, 1]), jax.random.PRNGKey(1), jnp.float32(5e-3))

    def run(kind, thresholds):
        update = functools.partial(sequential_update, PPO_STEP, ppo_apply, kind)
        return jax.device_get(jax.jit(update)(*args, thresholds=thresholds))

    clipped = run_ppo("clipped", data, params)
    raw = run_ppo("raw", data, params)
    one = run("clipped", jnp.ones(2))
    huge = run("clipped", jnp.full(2, 1e30))
    assert raw[2].by_position["factor_max"][1] > 1.0  # the clip matters on this problem
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(clipped), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(huge), jax.tree.leaves(raw), strict=True):
        np.testing.assert_array_equal(a, b)


def test_thresholds_by_position():
    """The fake problem with c = (1, 1.2, 0.9) by position: position 1 sees min(M, 1.2),
    position 2 min(M, 0.9)."""
    params, opt_state, data = fake_problem()
    thresholds = jnp.array([1.0, 1.2, 0.9])
    update = jax.jit(functools.partial(sequential_update, fake_step, fake_apply, "clipped"))
    _, _, metrics = jax.device_get(
        update(
            params,
            opt_state,
            data,
            jnp.asarray(ORDER),
            jax.random.PRNGKey(0),
            0.25,
            thresholds=thresholds,
        )
    )
    factors = expected_factors()
    expected = np.minimum(factors, np.asarray(thresholds)[:, None])
    np.testing.assert_allclose(metrics.by_position["weight_seen"], expected, rtol=1e-5)
    assert metrics.by_position["weight_seen"][1][0] == pytest.approx(1.2)  # M = 2 clipped to 1.2
    assert metrics.by_position["weight_seen"][2][0] == pytest.approx(0.8, rel=1e-5)  # M = 0.8 < 0.9


# -- the interleaved scheme of a shared actor ---------------------------------------------------

SHARED_DELTA = np.array([0.3, -0.2, 0.0])
SHARED_B = 8


def shared_problem(num_agents: int = 2):
    """One shared Gaussian mean; obs carry (agent id, sample index) so that the fake step can
    log whose samples it was given. The rollout policy is the initial mean."""
    rng = np.random.default_rng(3)
    mask = jnp.ones((num_agents, SHARED_B, D))
    actions = jnp.float32(rng.normal(scale=0.6, size=(num_agents, SHARED_B, D)))
    old = jax.vmap(lambda a, m: Gaussian(jnp.zeros(D), jnp.full(D, SIGMA), m).log_prob(a))(
        actions, mask
    )
    ids = np.stack(np.meshgrid(np.arange(num_agents), np.arange(SHARED_B), indexing="ij"), -1)
    data = ActorBatch(
        obs=jnp.float32(ids),
        action_mask=mask,
        actions=actions,
        old_log_prob=old,
        advantage=jnp.float32(rng.normal(size=(num_agents, SHARED_B))),
        active=jnp.ones((num_agents, SHARED_B)),
    )
    return data


@pytest.fixture(autouse=True)
def declare_fake_metrics(monkeypatch):
    """The fake steps' own reports (what they were given) are averaged over the updates like
    every step metric; a metric without a declared reduction is refused."""
    for name in ("weight_seen", "advantage_seen", "lr_seen", "weight_sum", "batch_size"):
        monkeypatch.setitem(REDUCTIONS, name, "mean")


def shared_apply(params, obs, mask):
    return Gaussian(jnp.broadcast_to(params["mean"], mask.shape), jnp.full(mask.shape, SIGMA), mask)


def logging_step(calls: int, epochs: int, num_minibatches: int) -> ActorStep:
    """Shifts the shared mean by SHARED_DELTA per call and logs, per call, the weight it got and
    the (agent, sample) ids of its minibatch in its optimizer state."""
    size = SHARED_B // num_minibatches

    def init(params):
        return {
            "count": jnp.zeros((), jnp.int32),
            "weights": jnp.zeros((calls, size)),
            "ids": jnp.zeros((calls, size, 2)),
        }

    def update(params, opt_state, batch, weight, lr):
        k = opt_state["count"]
        opt_state = {
            "count": k + 1,
            "weights": opt_state["weights"].at[k].set(weight),
            "ids": opt_state["ids"].at[k].set(batch.obs),
        }
        return {"mean": params["mean"] + SHARED_DELTA}, opt_state, {"lr_seen": lr}

    return ActorStep(init, update, epochs, num_minibatches)


def run_interleaved(step, data, order, kind="raw"):
    params = {"mean": jnp.zeros((1, D))}
    opt_state = jax.tree.map(lambda x: x[None], step.init(None))
    update = jax.jit(functools.partial(interleaved_update, step, shared_apply, kind))
    return jax.device_get(update(params, opt_state, data, order, jax.random.PRNGKey(4), 0.5))


def test_interleaved_steps_order_and_factor_reset():
    """2 agents, order (1, 0), 3 epochs × 2 minibatches: 12 steps, agents alternating within each
    minibatch on the same samples; per epoch the factor restarts at 1, so position 0 always has
    weight 1 and position 1 the ratio of the shared network after position 0's step."""
    num_agents, epochs, minibatches = 2, 3, 2
    calls = num_agents * epochs * minibatches
    data = shared_problem(num_agents)
    order = jnp.array([1, 0])
    params, opt_state, metrics = run_interleaved(
        logging_step(calls, epochs, minibatches), data, order
    )
    assert int(opt_state["count"][0]) == calls
    np.testing.assert_allclose(params["mean"][0], calls * SHARED_DELTA, rtol=1e-6)
    ids = opt_state["ids"][0]  # [calls, b, 2]
    weights = opt_state["weights"][0]
    actions = np.asarray(data.actions, np.float64)
    for call in range(calls):
        position = call % num_agents
        agent = int(order[position])
        np.testing.assert_array_equal(ids[call, :, 0], agent)
        if position == 1:  # the same samples as the step before, of the other agent
            np.testing.assert_array_equal(ids[call, :, 1], ids[call - 1, :, 1])
            samples = ids[call, :, 1].astype(int)
            previous = int(order[0])
            # after `call` steps the mean is call·δ; the ratio is against the rollout's mean 0
            ratio = np.exp(
                gaussian_log_prob(actions[previous, samples], call * SHARED_DELTA, 1.0)
                - gaussian_log_prob(actions[previous, samples], np.zeros(D), 1.0)
            )
            np.testing.assert_allclose(weights[call], ratio, rtol=1e-4)
        else:
            np.testing.assert_array_equal(weights[call], 1.0)
    # the two minibatches of an epoch partition the samples
    for epoch in range(epochs):
        seen = ids[epoch * 4 : epoch * 4 + 4 : 2, :, 1].reshape(-1)
        np.testing.assert_array_equal(np.sort(seen), np.arange(SHARED_B))
    np.testing.assert_array_equal(metrics.by_position["order"], order)
    np.testing.assert_array_equal(metrics.by_position["weight_mean"][0], 1.0)
    # raw weights are the factor: the position's metrics average (max) over the 6 updates
    np.testing.assert_allclose(
        metrics.by_position["factor_mean"][1], weights[1::2].mean(), rtol=1e-5
    )
    np.testing.assert_allclose(metrics.by_position["factor_max"][1], weights[1::2].max(), rtol=1e-6)


def test_interleaved_clipped_weight_never_exceeds_one():
    data = shared_problem(3)
    step = logging_step(3 * 2, 2, 1)
    _, opt_state, metrics = run_interleaved(step, data, jnp.array([0, 1, 2]), kind="clipped")
    assert np.all(opt_state["weights"] <= 1.0)
    assert np.all(metrics.by_position["weight_max"] <= 1.0)
    assert metrics.by_position["factor_max"][2] > 1.0  # the clip mattered


def test_interleaved_with_one_agent_is_plain_ppo():
    """One agent sharing with nobody: the interleaved scheme is PPO's epochs × minibatches, the
    same steps as the simultaneous (MAPPO) scheme on the same samples."""
    params, data = ppo_problem()
    one = jax.tree.map(lambda x: x[:1], data)
    shared = jax.tree.map(lambda x: x[:1], params)
    opt_state = jax.vmap(OPTIMIZER.init)(shared)
    key, lr = jax.random.PRNGKey(2), jnp.float32(5e-3)
    interleaved = jax.jit(functools.partial(interleaved_update, PPO_STEP, ppo_apply, "clipped"))
    plain = jax.jit(functools.partial(simultaneous_update, PPO_STEP, True, 0))
    p1, o1, m1 = jax.device_get(interleaved(shared, opt_state, one, jnp.array([0]), key, lr))
    p2, o2, m2 = jax.device_get(plain(shared, opt_state, one, key, lr))
    for a, b in zip(jax.tree.leaves((p1, o1)), jax.tree.leaves((p2, o2)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    moved = any(
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(shared), strict=True)
    )
    assert moved
    np.testing.assert_allclose(m1.by_agent["policy_loss"], m2.by_agent["policy_loss"], rtol=1e-5)
    np.testing.assert_array_equal(m1.by_position["weight_max"], [1.0])


def test_interleaved_counts_optimizer_steps_with_the_ppo_step():
    """The real PPO step on two agents with one shared actor: Adam's step count is
    N × epochs × minibatches = 2 × 3 × 2."""
    params, data = ppo_problem()
    shared = jax.tree.map(lambda x: x[:1], params)
    opt_state = jax.vmap(OPTIMIZER.init)(shared)
    update = jax.jit(functools.partial(interleaved_update, PPO_STEP, ppo_apply, "clipped"))
    _, new_opt, metrics = jax.device_get(
        update(shared, opt_state, data, jnp.array([1, 0]), jax.random.PRNGKey(0), 5e-3)
    )
    counts = [x for x in jax.tree.leaves(new_opt) if x.dtype == np.int32]
    assert counts and all(int(c[0]) == 2 * 3 * 2 for c in counts)
    assert (
        metrics.by_position["weight_mean"][0] == 1.0 and metrics.by_position["factor_max"][1] > 1.0
    )
    assert np.all(metrics.by_position["weight_max"] <= 1.0)
