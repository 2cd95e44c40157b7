"""The TRPO step: conjugate gradient, the Fisher-vector product, the trust region and the line
search, on tiny actors."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from lvmarl.algorithms import trpo
from lvmarl.algorithms.types import ActorBatch
from lvmarl.algorithms.weights import previous_agents_weight
from lvmarl.networks.distributions import Categorical, Gaussian
from lvmarl.networks.mlp import Actor

OBS_DIM = 5
BATCH = 32
SEEDS = 4
HIDDEN = (8,)
DEFAULTS = dict(cg_iters=10, cg_damping=0.1, ls_steps=10, backtrack_coef=0.8, accept_ratio=0.5)


def actor(discrete: bool, hidden=HIDDEN) -> Actor:
    """Categorical: 4 actions, some unavailable; Gaussian: 2 dimensions."""
    return Actor(hidden=hidden, action_dim=4 if discrete else 2, discrete=discrete)


def random_problem(rng: np.random.Generator, discrete: bool, hidden=HIDDEN, batch_size=BATCH):
    """Random actor parameters (far from the near-uniform init) and a batch, drawn with numpy so
    that building a problem compiles nothing. ``old_log_prob`` is left at zero."""
    net = actor(discrete, hidden)
    obs = rng.normal(size=(batch_size, OBS_DIM)).astype(np.float32)
    if discrete:
        # action 0 always available, the others unavailable with probability 0.3
        mask = (rng.uniform(size=(batch_size, net.action_dim)) < 0.7).astype(np.float32)
        mask[:, 0] = 1.0
        actions = np.array([[rng.choice(np.flatnonzero(row))] for row in mask], np.float32)
    else:
        mask = np.ones((batch_size, net.action_dim), np.float32)
        actions = rng.normal(scale=0.5, size=(batch_size, net.action_dim)).astype(np.float32)

    def leaf(path, shape):
        name = path[-1].key
        if name == "kernel":
            return rng.normal(size=shape.shape) / np.sqrt(shape.shape[0])
        return (name in ("scale", "log_std")) + 0.1 * rng.normal(size=shape.shape)

    shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), obs, mask)
    params = jax.tree_util.tree_map_with_path(lambda p, s: jnp.float32(leaf(p, s)), shapes)
    advantage = rng.normal(size=batch_size)
    advantage = ((advantage - advantage.mean()) / advantage.std()).astype(np.float32)
    active = (rng.uniform(size=batch_size) > 0.1).astype(np.float32)
    zeros = np.zeros(batch_size, np.float32)
    return params, ActorBatch(obs, mask, actions, zeros, advantage, active)


@functools.cache
def batched(discrete: bool):
    """Jitted, vmapped over seeds: log-probs of the batch actions, and the mean KL of a step."""
    apply = actor(discrete).apply

    def log_prob(params, batch):
        return apply(params, batch.obs, batch.action_mask).log_prob(batch.actions)

    def mean_kl(old_params, new_params, batch, kind):
        old = apply(old_params, batch.obs, batch.action_mask)
        new = apply(new_params, batch.obs, batch.action_mask)
        return trpo.policy_kl(old, new, kind).mean()

    return (
        jax.jit(jax.vmap(log_prob)),
        jax.jit(jax.vmap(mean_kl, in_axes=(0, 0, 0, None)), static_argnums=3),
    )


def make_problems(discrete: bool, seed: int = 0):
    """(params, batch) for SEEDS problems stacked on a leading axis; ``old_log_prob`` is the
    current policy's, so every ratio starts at 1."""
    rng = np.random.default_rng(seed)
    problems = [random_problem(rng, discrete) for _ in range(SEEDS)]
    params, batch = jax.tree.map(lambda *xs: jnp.stack(xs), *problems)
    return params, batch._replace(old_log_prob=batched(discrete)[0](params, batch))


def batched_step(discrete: bool, kl: str = "true"):
    """The TRPO ActorStep vmapped over seeds, with kl_threshold a traced argument so one
    compilation serves every threshold."""
    return _batched_step(discrete, kl)


@functools.cache
def _batched_step(discrete: bool, kl: str):
    apply = actor(discrete).apply

    def run(params, batch, weight, kl_threshold):
        step = trpo.make_trpo_step(apply, kl_threshold=kl_threshold, kl=kl, **DEFAULTS)
        new_params, _, metrics = step.update(params, (), batch, weight, 0.0)
        return new_params, metrics

    return jax.jit(jax.vmap(run, in_axes=(0, 0, 0, None)))


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6))
    a = (m @ m.T + 0.5 * np.eye(6)).astype(np.float32)
    b = rng.normal(size=6).astype(np.float32)
    x, info = jax.jit(lambda b: trpo.conjugate_gradient(lambda v: a @ v, b, iters=30))(b)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-3, atol=1e-4)
    assert info.rdotr_trace.shape == (31,)
    assert info.rdotr_trace[0] == pytest.approx(float(b @ b), rel=1e-6)
    assert info.iterations < 30  # stopped on the residual, not on the bound
    # the accumulated product is A x of the returned x (TRPO's sᵀAs needs no further product)
    np.testing.assert_allclose(info.product, a @ np.asarray(x), rtol=1e-4, atol=1e-5)


def test_conjugate_gradient_product_after_few_iterations():
    """Far from converged (3 of 8 iterations) the accumulated A x still equals A x."""
    rng = np.random.default_rng(1)
    m = rng.normal(size=(8, 8))
    a = (m @ m.T + 0.1 * np.eye(8)).astype(np.float32)
    b = rng.normal(size=8).astype(np.float32)
    x, info = trpo.conjugate_gradient(lambda v: a @ v, b, iters=3)
    assert info.iterations == 3
    np.testing.assert_allclose(info.product, a @ np.asarray(x), rtol=1e-5, atol=1e-5)


def test_conjugate_gradient_stops_on_residual():
    b = jnp.arange(1.0, 5.0)
    x, info = trpo.conjugate_gradient(lambda v: 2.0 * v, b, iters=10)
    np.testing.assert_allclose(x, b / 2.0, rtol=1e-6)
    assert int(info.iterations) == 1
    np.testing.assert_array_equal(info.rdotr_trace[1:], info.rdotr_trace[1])
    # a zero right-hand side needs no iteration and gives no NaN
    x, info = trpo.conjugate_gradient(lambda v: 2.0 * v, jnp.zeros(4), iters=10)
    assert int(info.iterations) == 0 and np.all(x == 0)


@pytest.mark.parametrize("discrete", [False, True])
def test_fisher_vector_product_matches_dense_hessian(discrete):
    rng = np.random.default_rng(1)
    hidden = (4,)
    apply = actor(discrete, hidden).apply
    params, batch = random_problem(rng, discrete, hidden, batch_size=8)
    flat, unravel = ravel_pytree(params)
    v = rng.normal(size=flat.shape).astype(np.float32)

    @jax.jit
    def products(params, batch, v):
        old = apply(params, batch.obs, batch.action_mask)
        results = {}
        for kind in trpo.KL_KINDS:

            def kl_flat(f, kind=kind):
                new = apply(unravel(f), batch.obs, batch.action_mask)
                return trpo.policy_kl(old, new, kind).mean()

            fvp = trpo.fisher_vector_product(
                lambda p, k=kl_flat: k(ravel_pytree(p)[0]), params, 0.1
            )
            hessian = jax.hessian(kl_flat)(ravel_pytree(params)[0])
            results[kind] = (fvp(v), hessian @ v + 0.1 * v, hessian)

            def kl_of_outputs(dist, kind=kind):
                if discrete:  # as make_trpo_step does: log-probs treated as logits
                    dist = Categorical(jax.nn.log_softmax(dist.log_probs, axis=-1))
                return trpo.policy_kl(old, dist, kind).mean()

            gauss_newton = trpo.gauss_newton_vector_product(
                lambda p: apply(p, batch.obs, batch.action_mask), kl_of_outputs, params, 0.1
            )
            results[kind + "_gauss_newton"] = (gauss_newton(v), hessian @ v + 0.1 * v, hessian)
        if not discrete:
            return results, None, None
        jac = jax.jacfwd(lambda f: apply(unravel(f), batch.obs, batch.action_mask).log_probs)
        return results, jac(ravel_pytree(params)[0]), old.probs()

    results, jac, probs = products(params, batch, v)
    for fvp, dense, _ in results.values():
        np.testing.assert_allclose(fvp, dense, atol=1e-4 * np.abs(dense).max())
    assert len(results) == 2 * len(trpo.KL_KINDS)
    true_hessian, reference_hessian = results["true"][2], results["reference"][2]
    if not discrete:
        np.testing.assert_array_equal(true_hessian, reference_hessian)
        return
    # the closed forms: Σ_a π_a J_aJ_aᵀ for the true KL (the Fisher), and Σ_a J_aJ_aᵀ over all
    # actions, unavailable ones included, for the reference's approximation
    fisher = np.einsum("ba,bap,baq->pq", probs, jac, jac) / batch.obs.shape[0]
    unweighted = np.einsum("bap,baq->pq", jac, jac) / batch.obs.shape[0]
    np.testing.assert_allclose(true_hessian, fisher, atol=1e-4 * np.abs(fisher).max())
    np.testing.assert_allclose(reference_hessian, unweighted, atol=1e-4 * np.abs(unweighted).max())
    assert np.abs(fisher - unweighted).max() > 0.1 * np.abs(fisher).max()


def test_kl_kinds():
    old = Gaussian(jnp.zeros((3, 2)), jnp.full((3, 2), 0.4), jnp.ones((3, 2)))
    new = Gaussian(jnp.full((3, 2), 0.1), jnp.full((3, 2), 0.5), jnp.ones((3, 2)))
    np.testing.assert_array_equal(trpo.policy_kl(old, new, "reference"), old.kl(new))
    available = jnp.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    p = Categorical.from_logits(jnp.array([[0.0, 1.0, 2.0], [0.5, 0.0, -1.0]]), available)
    q = Categorical.from_logits(jnp.array([[0.3, 0.7, -2.0], [0.0, 0.0, 0.0]]), available)
    delta = q.log_probs - p.log_probs
    # float32: the unavailable action's Δ rounds to exactly 0, as in the reference
    assert delta[0, 2] == 0.0
    np.testing.assert_allclose(
        trpo.policy_kl(p, q, "reference"), (jnp.exp(delta) - 1 - delta).sum(-1), rtol=1e-6
    )
    np.testing.assert_allclose(trpo.policy_kl(p, q, "true"), p.kl(q), rtol=1e-6)
    with pytest.raises(ValueError):
        trpo.policy_kl(p, q, "approx")
    with pytest.raises(ValueError):
        trpo.make_trpo_step(actor(True).apply, kl_threshold=0.01, kl="approx", **DEFAULTS)


@pytest.mark.parametrize(
    ("discrete", "kind"), [(False, "true"), (True, "true"), (True, "reference")]
)
def test_accepted_steps_stay_in_trust_region(discrete, kind):
    params, batch = make_problems(discrete)
    weight = jnp.ones_like(batch.advantage)
    accepted = []
    for delta in (0.01, 0.5):
        new_params, metrics = batched_step(discrete, kind)(params, batch, weight, delta)
        kl = np.asarray(batched(discrete)[1](params, new_params, batch, kind))
        ok = metrics["accepted"] == 1.0
        assert np.all(kl[ok] <= delta)
        np.testing.assert_allclose(metrics["kl"][ok], kl[ok], rtol=1e-4, atol=1e-7)
        assert np.all(metrics["actual_improvement"][ok] > 0)
        assert np.all(kl[~ok] == 0.0) and np.all(metrics["kl"][~ok] == 0.0)
        accepted.append(ok)
    assert np.any(accepted)


@pytest.mark.parametrize("discrete", [False, True])
def test_zero_advantages_are_rejected_and_change_nothing(discrete):
    params, batch = make_problems(discrete)
    batch = batch._replace(advantage=jnp.zeros_like(batch.advantage))
    weight = jnp.ones_like(batch.advantage)
    new_params, metrics = batched_step(discrete)(params, batch, weight, 0.01)
    assert np.all(metrics["accepted"] == 0.0)
    assert np.all(metrics["kl"] == 0.0) and np.all(metrics["backtracks"] == DEFAULTS["ls_steps"])
    jax.tree.map(np.testing.assert_array_equal, new_params, params)


@jax.jit
def useless_direction_step(theta0):
    """The surrogate rises along g only infinitesimally and falls quadratically everywhere the
    line search looks, so no candidate improves."""
    flat0 = ravel_pytree(theta0)[0]
    g = jnp.full_like(flat0, 1e-3)

    def surrogate(p):
        d = ravel_pytree(p)[0] - flat0
        return g @ d - 100.0 * d @ d

    def kl(p):
        d = ravel_pytree(p)[0] - flat0
        return 0.5 * d @ d

    return trpo.trpo_step(theta0, surrogate, kl, kl_threshold=0.01, **DEFAULTS)


def test_useless_gradient_direction_is_rejected():
    theta0 = {"a": jnp.array([0.3, -0.2]), "b": jnp.array([[1.0, 2.0, 3.0]])}
    new, info = useless_direction_step(theta0)
    assert not info.accepted and int(info.accepted_iteration) == DEFAULTS["ls_steps"]
    assert float(info.accepted_fraction) == 0.0 and float(info.actual_improvement) == 0.0
    assert np.all(info.candidate_improvement < 0)
    jax.tree.map(np.testing.assert_array_equal, new, theta0)
    # HARL reports the expected improvement shrunk once per rejected candidate
    assert float(info.expected_improvement_accepted) == pytest.approx(
        float(info.expected_improvement) * 0.8**10, rel=1e-5
    )


def test_line_search_backtracks_to_first_candidate_inside_region():
    """KL = ½‖d‖² + c‖d‖⁴ has Hessian I at d = 0, so the quadratic model underestimates it and
    the first candidates overshoot; the surrogate is linear, so only the KL test rejects."""
    delta, damping, coef, c = 0.5, 0.1, 0.8, 2.0
    g = jnp.array([0.5, -1.0, 2.0])

    def kl(d):
        sq = d @ d
        return 0.5 * sq + c * sq**2

    config = {**DEFAULTS, "cg_damping": damping, "backtrack_coef": coef}
    step = jax.jit(lambda d: trpo.trpo_step(d, lambda d: g @ d, kl, kl_threshold=delta, **config))
    new, info = step(jnp.zeros(3))
    # CG solves (1 + λ) s = g in one iteration, so ‖Δ‖² = 2δ/(1 + λ)
    sq = coef ** (2 * np.arange(10)) * 2 * delta / (1 + damping)
    expected_k = int(np.argmax(0.5 * sq + c * sq**2 < delta))
    assert expected_k > 0
    assert int(info.cg_iterations) == 1
    assert bool(info.accepted) and int(info.accepted_iteration) == expected_k
    assert int(info.backtracks) == expected_k
    np.testing.assert_array_equal(info.candidate_accepted, np.arange(10) >= expected_k)
    assert float(info.accepted_fraction) == pytest.approx(coef**expected_k, rel=1e-6)
    np.testing.assert_allclose(new, coef**expected_k * info.step_size * info.cg_solution, rtol=1e-6)
    assert float(info.kl) < delta
    assert float(info.expected_improvement_accepted) == pytest.approx(
        float(info.actual_improvement), rel=1e-5
    )


@pytest.mark.parametrize("discrete", [False, True])
def test_line_search_backtracks_on_a_network(discrete):
    params, batch = make_problems(discrete)
    weight = jnp.ones_like(batch.advantage)
    _, metrics = batched_step(discrete)(params, batch, weight, 8.0)
    assert np.any((metrics["backtracks"] > 0) & (metrics["accepted"] == 1.0))


@pytest.mark.parametrize("discrete", [False, True])
def test_clipped_weight_matters_only_above_one(discrete):
    params, batch = make_problems(discrete)
    step = batched_step(discrete)
    rng = np.random.default_rng(5)
    below = rng.uniform(0.2, 1.0, size=batch.advantage.shape).astype(np.float32)
    above = below.copy()
    above[:, ::3] *= 3.0
    for factor, same in ((below, True), (above, False)):
        raw, _ = step(params, batch, previous_agents_weight(factor, "raw"), 0.01)
        clipped, _ = step(params, batch, previous_agents_weight(factor, "clipped"), 0.01)
        equal = jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), raw, clipped))
        assert all(equal) if same else not all(equal)


def test_metrics_are_scalars_with_the_ppo_keys():
    params, batch = make_problems(discrete=False)
    new_params, metrics = batched_step(False)(params, batch, jnp.ones_like(batch.advantage), 0.01)
    ppo_keys = {"policy_loss", "entropy", "clip_fraction", "approx_kl", "grad_norm", "adv_variance"}
    assert set(metrics) == ppo_keys | {
        "kl",
        "backtracks",
        "accepted",
        "expected_improvement",
        "actual_improvement",
    }
    assert all(value.shape == (SEEDS,) for value in metrics.values())
    assert np.all(metrics["clip_fraction"] == 0.0)
    assert np.all(np.isfinite(np.stack(list(metrics.values()))))
    # at the old parameters every ratio is 1, so −L after the step is −(L₀ + improvement)
    initial = -np.asarray((batch.advantage * batch.active).sum(1) / batch.active.sum(1))
    np.testing.assert_allclose(
        metrics["policy_loss"], initial - metrics["actual_improvement"], rtol=1e-4, atol=1e-6
    )


@pytest.mark.slow  # a fresh process compiling eight programs, about 20 s
def test_trpo_step_benchmark_prints_its_breakdown():
    """benchmarks/trpo_step.py at tiny shapes: it runs on the current API and prints every part
    of the step (the numbers themselves are the benchmark's, not the test's)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "benchmarks" / "trpo_step.py"
    shapes = ["--samples", "64", "--obs", "6", "--actions", "2", "--hidden", "16,16"]
    result = subprocess.run(
        [sys.executable, str(script), *shapes, "--repeats", "1"],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    report = json.loads(result.stdout)
    assert report["shapes"] == {
        "samples": 64,
        "obs": 6,
        "actions": 2,
        "hidden": [16, 16],
        "discrete": False,
    }
    for name in ("step_ms", "step_cg_1_ms", "product_ms", "forward_ms", "forward_backward_ms"):
        assert np.isfinite(report[name]) and report[name] > 0, name
    assert set(report["dots_ms"]) == {"forward", "weight_gradient"}
    bound = 3 * report["dots_ms"]["forward"] + report["dots_ms"]["weight_gradient"]
    assert report["product_dots_bound_ms"] == pytest.approx(bound, abs=0.01)
