"""The action distributions against closed-form numpy formulas: a diagonal Gaussian whose padded
dimensions are excluded by ``dim_mask``, and a categorical whose unavailable actions are masked."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.networks.distributions import UNAVAILABLE_LOGIT, Categorical, Gaussian, flat_draw
from lvmarl.networks.mlp import Actor

LOG_2PI = np.log(2.0 * np.pi)


# -- Gaussian -------------------------------------------------------------------------------


def gaussian_problem(seed: int = 0):
    """Three samples of a 3-dimensional Gaussian; sample 1 has dimension 2 padded, sample 2 has
    dimensions 1 and 2 padded. Padded entries hold garbage that must not matter."""
    rng = np.random.default_rng(seed)
    mask = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0]], np.float64)
    mean = rng.normal(size=(3, 3))
    std = rng.uniform(0.2, 0.9, size=(3, 3))
    action = rng.normal(size=(3, 3))
    garbage = mask == 0
    mean[garbage] = 1e3
    action[garbage] = -1e3
    std[garbage] = 1e-3
    return mean, std, mask, action


def as_gaussian(mean, std, mask) -> Gaussian:
    return Gaussian(jnp.float32(mean), jnp.float32(std), jnp.float32(mask))


def test_gaussian_log_prob_sums_real_dimensions_only():
    mean, std, mask, action = gaussian_problem()
    dist = as_gaussian(mean, std, mask)
    expected = np.zeros(3)
    for b in range(3):
        for d in range(3):
            if mask[b, d]:
                z = (action[b, d] - mean[b, d]) / std[b, d]
                expected[b] += -0.5 * z * z - np.log(std[b, d]) - 0.5 * LOG_2PI
    np.testing.assert_allclose(dist.log_prob(jnp.float32(action)), expected, rtol=1e-5)
    per_dim = np.asarray(dist.log_prob_per_dim(jnp.float32(action)))
    assert np.all(per_dim[mask == 0] == 0.0)


def test_gaussian_entropy_sums_real_dimensions_only():
    mean, std, mask, _ = gaussian_problem(1)
    expected = [
        sum(0.5 + 0.5 * LOG_2PI + np.log(std[b, d]) for d in range(3) if mask[b, d])
        for b in range(3)
    ]
    np.testing.assert_allclose(as_gaussian(mean, std, mask).entropy(), expected, rtol=1e-5)


def test_gaussian_entropy_with_broadcast_std():
    """The actor passes a std broadcast to the mean's shape; a [D] std must give the same."""
    mean, std, mask, _ = gaussian_problem(2)
    row = std[0]
    expected = [
        sum(0.5 + 0.5 * LOG_2PI + np.log(row[d]) for d in range(3) if mask[b, d]) for b in range(3)
    ]
    dist = Gaussian(jnp.float32(mean), jnp.float32(row), jnp.float32(mask))
    np.testing.assert_allclose(dist.entropy(), expected, rtol=1e-5)


def test_gaussian_kl_exact_over_real_dimensions():
    mean_p, std_p, mask, _ = gaussian_problem(3)
    mean_q, std_q, _, _ = gaussian_problem(4)
    expected = np.zeros(3)
    for b in range(3):
        for d in range(3):
            if mask[b, d]:
                expected[b] += (
                    np.log(std_q[b, d] / std_p[b, d])
                    + (std_p[b, d] ** 2 + (mean_p[b, d] - mean_q[b, d]) ** 2)
                    / (2.0 * std_q[b, d] ** 2)
                    - 0.5
                )
    p = as_gaussian(mean_p, std_p, mask)
    q = as_gaussian(mean_q, std_q, mask)
    np.testing.assert_allclose(p.kl(q), expected, rtol=1e-5)
    np.testing.assert_allclose(p.kl(p), np.zeros(3), atol=1e-6)


def test_gaussian_sample_and_mode_zero_on_padded_dimensions():
    mean, std, mask, _ = gaussian_problem(5)
    dist = as_gaussian(mean, std, mask)
    np.testing.assert_allclose(dist.mode(), mean * mask, rtol=1e-6)
    sample = np.asarray(dist.sample(jax.random.PRNGKey(0)))
    assert np.all(sample[mask == 0] == 0.0)
    assert np.all(sample[mask == 1] != 0.0)


def test_gaussian_sample_moments():
    mean = jnp.array([0.5, -1.0])
    std = jnp.array([0.3, 0.1])
    dist = Gaussian(jnp.broadcast_to(mean, (20000, 2)), jnp.broadcast_to(std, (20000, 2)), 1.0)
    sample = np.asarray(dist.sample(jax.random.PRNGKey(1)))
    # standard errors: std/sqrt(20000) ≈ 0.002 (mean), std/sqrt(2·20000) ≈ 0.0015 (std)
    np.testing.assert_allclose(sample.mean(0), mean, atol=0.01)
    np.testing.assert_allclose(sample.std(0), std, rtol=0.03)


def test_actor_std_starts_at_half_sigmoid_one_and_is_bounded():
    """σ = 0.5 · sigmoid(θ), θ initialised to 1 (docs/algorithms.md, "Networks"): 0.3655 at
    init, < 0.5 always."""
    actor = Actor(hidden=(4,), action_dim=3, discrete=False)
    obs = jnp.ones((2, 5))
    mask = jnp.array([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    params = actor.init(jax.random.PRNGKey(0), obs, mask)
    dist = actor.apply(params, obs, mask)
    np.testing.assert_allclose(dist.std, 0.5 / (1.0 + np.exp(-1.0)), rtol=1e-6)
    np.testing.assert_array_equal(dist.dim_mask, mask)
    big = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.full_like(x, 50.0) if path[-1].key == "log_std" else x, params
    )
    assert np.all(np.asarray(actor.apply(big, obs, mask).std) <= 0.5)


# -- Categorical ----------------------------------------------------------------------------

LOGITS = np.array(
    [
        [0.3, -1.2, 2.0, 0.5, 7.0],  # the largest logit is unavailable
        [1.0, 1.0, 1.0, 1.0, 1.0],
        [-0.4, 0.9, 0.1, -2.0, 0.0],
        [5.0, -3.0, 0.2, 0.2, 1.0],
    ]
)
AVAILABLE = np.array(
    [
        [1, 1, 1, 1, 0],
        [0, 1, 0, 1, 1],
        [1, 1, 1, 1, 1],
        [0, 0, 1, 0, 0],  # a single available action
    ],
    np.float64,
)


def reference_log_probs(logits: np.ndarray, available: np.ndarray) -> np.ndarray:
    """log-softmax over the available actions only; NaN marks the unavailable ones."""
    out = np.full(logits.shape, np.nan)
    for b in range(logits.shape[0]):
        idx = np.flatnonzero(available[b])
        top = logits[b, idx].max()
        lse = top + np.log(np.sum(np.exp(logits[b, idx] - top)))
        out[b, idx] = logits[b, idx] - lse
    return out


def categorical(logits=LOGITS, available=AVAILABLE) -> Categorical:
    return Categorical.from_logits(jnp.float32(logits), jnp.float32(available))


def test_categorical_log_prob_of_available_actions():
    dist = categorical()
    expected = reference_log_probs(LOGITS, AVAILABLE)
    for action in range(5):
        rows = AVAILABLE[:, action] == 1
        got = np.asarray(dist.log_prob(jnp.full((4,), action, jnp.float32)))
        np.testing.assert_allclose(got[rows], expected[rows, action], rtol=1e-5, atol=1e-6)
        # unavailable actions get (practically) zero probability
        assert np.all(got[~rows] < -1e9)
    # actions stored as [..., 1] floats, as in the rollout buffer
    buffer_actions = jnp.array([[2.0], [4.0], [0.0], [2.0]])
    np.testing.assert_allclose(
        dist.log_prob(buffer_actions),
        [expected[0, 2], expected[1, 4], expected[2, 0], 0.0],
        rtol=1e-5,
        atol=1e-6,
    )


def test_categorical_probabilities_vanish_on_unavailable_actions():
    probs = np.asarray(categorical().probs())
    assert np.all(probs[AVAILABLE == 0] == 0.0)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-6)


def test_categorical_entropy_unavailable_contribute_zero():
    log_p = reference_log_probs(LOGITS, AVAILABLE)
    expected = [
        -sum(np.exp(log_p[b, a]) * log_p[b, a] for a in range(5) if AVAILABLE[b, a])
        for b in range(4)
    ]
    entropy = np.asarray(categorical().entropy())
    assert np.all(np.isfinite(entropy))
    np.testing.assert_allclose(entropy, expected, rtol=1e-5, atol=1e-6)
    assert entropy[3] == pytest.approx(0.0, abs=1e-7)  # one available action
    assert entropy[1] == pytest.approx(np.log(3.0), rel=1e-6)  # three equal logits


def test_categorical_true_kl():
    rng = np.random.default_rng(0)
    other_logits = rng.normal(size=LOGITS.shape)
    log_p = reference_log_probs(LOGITS, AVAILABLE)
    log_q = reference_log_probs(other_logits, AVAILABLE)
    expected = [
        sum(np.exp(log_p[b, a]) * (log_p[b, a] - log_q[b, a]) for a in range(5) if AVAILABLE[b, a])
        for b in range(4)
    ]
    p, q = categorical(), categorical(other_logits)
    kl = np.asarray(p.kl(q))
    np.testing.assert_allclose(kl, expected, rtol=1e-5, atol=1e-6)
    # not the reference's approximation Σ_c (e^Δ − 1 − Δ), which differs for these logits
    approx = [
        sum(
            np.exp(log_q[b, a] - log_p[b, a]) - 1.0 - (log_q[b, a] - log_p[b, a])
            for a in range(5)
            if AVAILABLE[b, a]
        )
        for b in range(3)
    ]
    assert not np.allclose(kl[:3], approx, rtol=1e-2)
    np.testing.assert_allclose(p.kl(p), np.zeros(4), atol=1e-6)


def test_categorical_samples_never_unavailable_and_follow_probs():
    dist = categorical()
    n = 4000
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    samples = np.asarray(jax.vmap(dist.sample)(keys))  # [n, 4, 1]
    assert samples.shape == (n, 4, 1)
    assert samples.dtype == np.float32
    index = samples[..., 0].astype(int)
    for b in range(4):
        assert np.all(AVAILABLE[b, index[:, b]] == 1), f"row {b} sampled an unavailable action"
        freq = np.bincount(index[:, b], minlength=5) / n
        expected = np.exp(np.nan_to_num(reference_log_probs(LOGITS, AVAILABLE), nan=-np.inf))[b]
        # binomial standard error ≤ 0.5/sqrt(4000) ≈ 0.008
        np.testing.assert_allclose(freq, expected, atol=0.04)


def test_categorical_mode_is_best_available_action():
    mode = np.asarray(categorical().mode())
    assert mode.shape == (4, 1)
    # row 0: logit 7.0 is unavailable, the best available is action 2; row 1: ties among the
    # available 1, 3, 4 resolve to the first; row 2: action 1; row 3: the only available one
    np.testing.assert_array_equal(mode[:, 0], [2.0, 1.0, 1.0, 2.0])


def test_unavailable_logit_keeps_differences_finite():
    """Ratios of two masked policies stay finite (no −inf − −inf = NaN)."""
    p, q = categorical(), categorical(LOGITS + 1.0)
    diff = np.asarray(p.log_probs - q.log_probs)
    assert np.all(np.isfinite(diff))
    assert UNAVAILABLE_LOGIT > -np.inf


# -- noise: what a sample is made of --------------------------------------------------------


def _both_kinds():
    mean = jax.random.normal(jax.random.PRNGKey(3), (6, 4))
    gaussian = Gaussian(mean, jnp.full((6, 4), 0.4), jnp.ones((6, 4)))
    logits = jax.random.normal(jax.random.PRNGKey(4), (6, 4)) * 2
    available = jnp.ones((6, 4)).at[0, 1].set(0)
    return gaussian, Categorical.from_logits(logits, available)


@pytest.mark.parametrize("kind", [0, 1], ids=["gaussian", "categorical"])
def test_a_sample_is_made_of_its_noise_and_an_abstract_distribution_draws_the_same(kind):
    dist = _both_kinds()[kind]
    key = jax.random.PRNGKey(11)
    noise = dist.noise(key)
    np.testing.assert_array_equal(dist.sample(key), dist.sample_with(noise))
    # only the shapes are read: the abstract distribution of jax.eval_shape draws the same
    abstract = jax.eval_shape(lambda: dist)
    np.testing.assert_array_equal(abstract.noise(key), noise)


def test_categorical_sample_is_jax_random_categorical():
    _, dist = _both_kinds()
    for seed in range(5):
        key = jax.random.PRNGKey(seed)
        expected = jax.random.categorical(key, dist.log_probs)[..., None].astype(jnp.float32)
        np.testing.assert_array_equal(dist.sample(key), expected)


def test_flat_draws_are_the_draws_of_the_shape():
    """``flat_draw``: one draw of prod(shape) numbers reshaped is the draw of the shape itself,
    bit for bit (what lets the distributions draw flat, for a shorter compile)."""
    key = jax.random.PRNGKey(11)
    for draw in (jax.random.normal, jax.random.gumbel):
        for shape in ((7,), (4, 5), (3, 2, 6), (2, 3, 4, 5)):
            flat = flat_draw(draw, key, shape, jnp.float32)
            np.testing.assert_array_equal(flat, draw(key, shape, jnp.float32))
