"""Advantages, value normalization, the value loss and advantage normalization, against values
computed by hand (numpy loops in float64, never the functions under test)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.algorithms import value_norm
from lvmarl.algorithms.critic import huber, normalized_targets, value_loss
from lvmarl.algorithms.gae import gae
from lvmarl.algorithms.types import masked_variance, normalize_advantages

# -- GAE ------------------------------------------------------------------------------------


def test_gae_tiny_rollout_by_hand():
    """γ = λ = 0.5, three steps: a step, a termination, then a step cut by the rollout end.

    t=2: δ = 1 + 0.5·4 − 1 = 2, A = 2
    t=1 (terminated): δ = 2 − 3 = −1, A = −1 (nothing after a termination)
    t=0: δ = 0 + 0.5·3 − 2 = −0.5, A = −0.5 + 0.25·(−1) = −0.75
    """
    rewards = jnp.array([0.0, 2.0, 1.0])
    values = jnp.array([2.0, 3.0, 1.0])
    next_values = jnp.array([3.0, 99.0, 4.0])  # 99: ignored at a termination
    terminated = jnp.array([False, True, False])
    truncated = jnp.zeros(3, bool)
    out = gae(rewards, values, next_values, terminated, truncated, 0.5, 0.5)
    np.testing.assert_allclose(out.advantages, [-0.75, -1.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(out.returns, [1.25, 2.0, 3.0], rtol=1e-6)


def reference_gae(rewards, values, next_values, terminated, truncated, gamma, lam, mode):
    """A plain backward loop over time for every environment column, in float64."""
    T, E = rewards.shape
    adv = np.zeros((T, E))
    ret = np.zeros((T, E))
    for e in range(E):
        carry = 0.0
        for t in reversed(range(T)):
            if terminated[t, e]:
                adv[t, e] = rewards[t, e] - values[t, e]
            elif truncated[t, e]:
                if mode == "bootstrap":
                    adv[t, e] = rewards[t, e] + gamma * next_values[t, e] - values[t, e]
                else:  # the reference's bad transition
                    adv[t, e] = 0.0
            else:
                delta = rewards[t, e] + gamma * next_values[t, e] - values[t, e]
                adv[t, e] = delta + gamma * lam * carry
            carry = adv[t, e]
            ret[t, e] = adv[t, e] + values[t, e]
    return adv, ret


def rollout_with_termination_and_truncation():
    """T=7, E=2. Env 0: episode ends by termination at t=1, by truncation at t=4, then runs on
    past the rollout end. Env 1: a truncation at t=2 and a termination at t=5."""
    rng = np.random.default_rng(0)
    T, E = 7, 2
    rewards = rng.normal(size=(T, E))
    values = rng.normal(size=(T, E))
    terminated = np.zeros((T, E), bool)
    truncated = np.zeros((T, E), bool)
    terminated[1, 0] = truncated[4, 0] = True
    truncated[2, 1] = terminated[5, 1] = True
    # inside an episode the next value is V(s_{t+1}); at an episode end it is the value of the
    # true final state (a fresh draw, not the next episode's first value)
    next_values = np.concatenate([values[1:], rng.normal(size=(1, E))])
    ends = terminated | truncated
    next_values[ends] = rng.normal(size=ends.sum()) * 3.0
    return rewards, values, next_values, terminated, truncated


@pytest.mark.parametrize("mode", ["bootstrap", "zero"])
def test_gae_with_termination_and_truncation(mode):
    rewards, values, next_values, terminated, truncated = rollout_with_termination_and_truncation()
    gamma, lam = 0.99, 0.95
    out = gae(
        jnp.float32(rewards),
        jnp.float32(values),
        jnp.float32(next_values),
        jnp.asarray(terminated),
        jnp.asarray(truncated),
        gamma,
        lam,
        mode,
    )
    adv, ret = reference_gae(rewards, values, next_values, terminated, truncated, gamma, lam, mode)
    np.testing.assert_allclose(out.advantages, adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.returns, ret, rtol=1e-5, atol=1e-5)
    if mode == "bootstrap":
        # δ at the truncation uses the final state's value
        expected = rewards[4, 0] + gamma * next_values[4, 0] - values[4, 0]
        assert float(out.advantages[4, 0]) == pytest.approx(expected, rel=1e-5)
    else:
        # advantage 0 and target V(s_t) at the truncated step
        assert float(out.advantages[4, 0]) == 0.0 and float(out.advantages[2, 1]) == 0.0
        assert float(out.returns[4, 0]) == pytest.approx(values[4, 0], rel=1e-6)
        assert float(out.returns[2, 1]) == pytest.approx(values[2, 1], rel=1e-6)
        # the step before bootstraps from V(s_4) through δ only
        expected = rewards[3, 0] + gamma * values[4, 0] - values[3, 0]
        assert float(out.advantages[3, 0]) == pytest.approx(expected, rel=1e-5)


def test_gae_modes_differ_only_up_to_a_truncation():
    rewards, values, next_values, terminated, truncated = rollout_with_termination_and_truncation()
    args = [jnp.float32(x) for x in (rewards, values, next_values)]
    flags = (jnp.asarray(terminated), jnp.asarray(truncated))
    boot = np.asarray(gae(*args, *flags, 0.99, 0.95, "bootstrap").advantages)
    zero = np.asarray(gae(*args, *flags, 0.99, 0.95, "zero").advantages)
    # env 0: steps 2..4 lead to the truncation at 4; steps 5, 6 and 0, 1 do not
    np.testing.assert_array_equal(boot[[0, 1, 5, 6], 0], zero[[0, 1, 5, 6], 0])
    assert np.all(boot[2:5, 0] != zero[2:5, 0])


def test_gae_ignores_final_value_at_termination():
    rewards, values, next_values, terminated, truncated = rollout_with_termination_and_truncation()
    changed = next_values.copy()
    changed[terminated] = 1e4
    for mode in ("bootstrap", "zero"):
        a = gae(
            *map(jnp.float32, (rewards, values, next_values)), terminated, truncated, 0.9, 0.9, mode
        )
        b = gae(
            *map(jnp.float32, (rewards, values, changed)), terminated, truncated, 0.9, 0.9, mode
        )
        np.testing.assert_array_equal(a.advantages, b.advantages, err_msg=mode)


# -- ValueNorm ------------------------------------------------------------------------------

BETA = 0.99999


def reference_value_norm(batches):
    """The debiased EMA moments after folding in ``batches`` (float64)."""
    mean = mean_sq = debias = 0.0
    for x in batches:
        x = np.asarray(x, np.float64)
        mean = mean * BETA + x.mean() * (1 - BETA)
        mean_sq = mean_sq * BETA + (x**2).mean() * (1 - BETA)
        debias = debias * BETA + (1 - BETA)
    mu = mean / max(debias, 1e-5)
    var = max(mean_sq / max(debias, 1e-5) - mu**2, 1e-2)
    return mu, var, (mean, mean_sq, debias)


def test_value_norm_update_normalize_denormalize():
    batches = [np.array([1.0, 2.0, 3.0, 6.0]), np.array([-4.0, 0.5, 10.0])]
    state = value_norm.init()
    for x in batches:
        state = value_norm.update(state, jnp.float32(x))
    mu, var, (mean, mean_sq, debias) = reference_value_norm(batches)
    np.testing.assert_allclose(state.running_mean, mean, rtol=1e-5)
    np.testing.assert_allclose(state.running_mean_sq, mean_sq, rtol=1e-5)
    np.testing.assert_allclose(state.debiasing_term, debias, rtol=1e-5)
    got_mu, got_var = value_norm.mean_var(state)
    # two batches with weights ≈ 1/2 each: debiased mean ≈ (3 + 6.5/3)/2
    assert mu == pytest.approx((3.0 + 6.5 / 3.0) / 2.0, rel=1e-4)
    np.testing.assert_allclose(got_mu, mu, rtol=1e-4)
    np.testing.assert_allclose(got_var, var, rtol=1e-4)
    x = np.array([-3.0, 0.0, 7.5])
    np.testing.assert_allclose(
        value_norm.normalize(state, jnp.float32(x)), (x - mu) / np.sqrt(var), rtol=1e-5
    )
    np.testing.assert_allclose(
        value_norm.denormalize(state, jnp.float32(x)), x * np.sqrt(var) + mu, rtol=1e-5
    )
    np.testing.assert_allclose(
        value_norm.denormalize(state, value_norm.normalize(state, jnp.float32(x))), x, rtol=1e-5
    )


def test_value_norm_variance_floor():
    """A constant batch has variance 0; the floor 1e-2 makes the std 0.1."""
    state = value_norm.update(value_norm.init(), jnp.full((5,), 3.0))
    mu, var = value_norm.mean_var(state)
    assert float(mu) == pytest.approx(3.0, rel=1e-5)
    assert float(var) == pytest.approx(1e-2, rel=1e-6)
    assert float(value_norm.normalize(state, jnp.float32(3.5))) == pytest.approx(5.0, rel=1e-4)
    assert float(value_norm.denormalize(state, jnp.float32(-2.0))) == pytest.approx(2.8, rel=1e-5)
    # before any update the debiasing term is floored at 1e-5: mean 0, variance at the floor
    fresh = value_norm.init()
    assert float(value_norm.normalize(fresh, jnp.float32(0.3))) == pytest.approx(3.0, rel=1e-6)


def test_normalized_targets_update_first_then_normalize():
    returns = jnp.array([1.0, 5.0, -2.0, 4.0])
    targets, state = normalized_targets(value_norm.init(), returns, use_value_norm=True)
    r = np.asarray(returns, np.float64)
    np.testing.assert_allclose(targets, (r - r.mean()) / r.std(), rtol=1e-4)
    assert float(state.debiasing_term) == pytest.approx(1e-5, rel=1e-4)
    same, untouched = normalized_targets(value_norm.init(), returns, use_value_norm=False)
    np.testing.assert_array_equal(same, returns)
    assert float(untouched.debiasing_term) == 0.0


# -- the value loss -------------------------------------------------------------------------


def reference_huber(e: float, delta: float) -> float:
    return 0.5 * e * e if abs(e) <= delta else delta * (abs(e) - 0.5 * delta)


def test_huber_inside_and_outside_delta():
    errors = np.array([-3.0, -1.0, 0.0, 0.4, 1.0, 2.5])
    expected = [2.5, 0.5, 0.0, 0.08, 0.5, 2.5 - 0.5]  # δ = 1
    np.testing.assert_allclose(huber(jnp.float32(errors), 1.0), expected, rtol=1e-6)
    np.testing.assert_allclose(
        huber(jnp.float32(errors), 10.0), 0.5 * errors**2, rtol=1e-6
    )  # all inside a large δ


# (V, V_old, target) with value_clip 0.2 and Huber δ 1; V_clipped = V_old + clip(V − V_old, ±0.2)
VALUE_CASES = np.array(
    [
        [0.1, 0.0, 0.5],  # inside the clip: V_clipped = V, both terms 0.08
        [1.0, 0.0, 1.0],  # clipped to 0.2: plain 0, clipped 0.5·0.8² = 0.32 (max: clipped)
        [1.0, 0.0, -1.0],  # clipped to 0.2: plain huber(−2) = 1.5 (outside δ), clipped 0.7
        [-0.5, 0.0, 3.0],  # clipped to −0.2: plain huber(3.5) = 3.0, clipped huber(3.2) = 2.7
        [-0.5, 0.0, -0.4],  # clipped to −0.2: plain 0.005, clipped 0.02
    ]
)
EXPECTED_CLIPPED_MAX = [0.08, 0.32, 1.5, 3.0, 0.02]
EXPECTED_PLAIN = [0.08, 0.0, 1.5, 3.0, 0.005]


def test_value_loss_cases_by_hand():
    values, old, targets = (jnp.float32(VALUE_CASES[:, i]) for i in range(3))
    for i, (v, v_old, t) in enumerate(VALUE_CASES):
        clipped = v_old + np.clip(v - v_old, -0.2, 0.2)
        expected = max(reference_huber(t - v, 1.0), reference_huber(t - clipped, 1.0))
        assert expected == pytest.approx(EXPECTED_CLIPPED_MAX[i])
        one = value_loss(values[i : i + 1], old[i : i + 1], targets[i : i + 1], 0.2, 1.0)
        assert float(one) == pytest.approx(expected, rel=1e-5), f"case {i}"
    loss = value_loss(values, old, targets, 0.2, 1.0)
    assert float(loss) == pytest.approx(np.mean(EXPECTED_CLIPPED_MAX), rel=1e-5)
    plain = value_loss(values, old, targets, 0.2, 1.0, use_clipped=False)
    assert float(plain) == pytest.approx(np.mean(EXPECTED_PLAIN), rel=1e-5)


def test_value_loss_random_against_loop():
    rng = np.random.default_rng(3)
    v, v_old, t = rng.normal(scale=4.0, size=(3, 64))
    expected = np.mean(
        [
            max(
                reference_huber(t[i] - v[i], 2.0),
                reference_huber(t[i] - (v_old[i] + np.clip(v[i] - v_old[i], -0.3, 0.3)), 2.0),
            )
            for i in range(64)
        ]
    )
    got = value_loss(jnp.float32(v), jnp.float32(v_old), jnp.float32(t), 0.3, 2.0)
    assert float(got) == pytest.approx(expected, rel=1e-5)


# -- advantage normalization ----------------------------------------------------------------


def test_normalize_advantages_over_active_samples_only():
    advantage = np.array([1.0, 2.0, 1000.0, 4.0, -500.0, 7.0])
    active = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    live = advantage[active == 1]  # 1, 2, 4, 7: mean 3.5, population std sqrt(5.25)
    mean, std = 3.5, np.sqrt(5.25)
    assert live.mean() == mean and live.std() == pytest.approx(std)
    got = np.asarray(normalize_advantages(jnp.float32(advantage), jnp.float32(active)))
    np.testing.assert_allclose(got, (advantage - mean) / (std + 1e-5), rtol=1e-5)
    assert got[active == 1].mean() == pytest.approx(0.0, abs=1e-6)
    assert got[active == 1].std() == pytest.approx(1.0, rel=1e-4)
    var = masked_variance(jnp.float32(advantage), jnp.float32(active))
    assert float(var) == pytest.approx(5.25, rel=1e-6)


def test_normalize_advantages_all_active_and_all_inactive():
    advantage = jnp.array([3.0, -1.0, 2.0, 0.0])
    got = np.asarray(normalize_advantages(advantage, jnp.ones(4)))
    a = np.asarray(advantage, np.float64)
    np.testing.assert_allclose(got, (a - a.mean()) / (a.std() + 1e-5), rtol=1e-5)
    # no active sample: finite output (mean and variance of nothing are 0)
    assert np.all(np.isfinite(np.asarray(normalize_advantages(advantage, jnp.zeros(4)))))
