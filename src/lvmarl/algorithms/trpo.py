"""The TRPO actor step (docs/algorithms.md, "TRPO step"): maximize the weighted surrogate under
a mean-KL trust region, with a conjugate-gradient natural-gradient direction and a backtracking
line search.

One step per agent per iteration on the whole batch (the ``ActorStep`` asks its scheme for one
pass in one minibatch); no optimizer and no entropy bonus. The
Fisher matrix is never formed: conjugate gradient only needs Hessian-vector products of the
mean KL, computed forward-over-reverse on the flattened parameters.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from lvmarl.algorithms.types import ActorBatch, ActorStep, PolicyApply, masked_mean, masked_variance
from lvmarl.networks.distributions import Categorical, Gaussian

KLKind = Literal["true", "reference"]
KL_KINDS: tuple[str, ...] = ("true", "reference")


class CGInfo(NamedTuple):
    """iterations: [] int32, matrix-vector products used; rdotr_trace: [iters + 1], the squared
    residual before the first iteration and after each one, held at its last value once the
    iteration stops; product [P]: A x of the returned x, accumulated from the products CG made
    (x = Σ αₖpₖ, so A x = Σ αₖ A pₖ): no further product is needed for it."""

    iterations: jax.Array
    rdotr_trace: jax.Array
    product: jax.Array


class TRPOInfo(NamedTuple):
    """Everything the step computed; P is the number of parameters, K = ``ls_steps``.

    surrogate_initial []: L(θ_old).  g [P]: ∇L at θ_old.  cg_solution [P]: s ≈ (F + λI)⁻¹ g.
    cg_iterations [] and cg_rdotr_trace [cg_iters + 1]: see ``CGInfo``.
    shs []: sᵀ(F + λI)s, from CG's accumulated product (HARL computes it with one more
    product, and stores half of it under the same name).
    step_size []: β = sqrt(2δ / shs).  expected_improvement []: gᵀΔ for the full step Δ = βs.
    candidate_kl, candidate_improvement, candidate_accepted [K]: mean KL, L(θ_k) − L(θ_old) and
    the acceptance test of θ_k = θ_old + coefᵏ Δ.
    accepted [] bool; accepted_iteration [] int32 (K if none); accepted_fraction [] (coefᵏ, 0 if
    none); kl [] and actual_improvement [] of the accepted step (0 if none);
    expected_improvement_accepted []: e·coefᵏ with k = accepted_iteration, what HARL reports
    (e·coefᴷ when nothing is accepted); backtracks []: rejected candidates before the accepted
    one (K if none), equal to accepted_iteration.
    """

    surrogate_initial: jax.Array
    g: jax.Array
    cg_solution: jax.Array
    cg_iterations: jax.Array
    cg_rdotr_trace: jax.Array
    shs: jax.Array
    step_size: jax.Array
    expected_improvement: jax.Array
    candidate_kl: jax.Array
    candidate_improvement: jax.Array
    candidate_accepted: jax.Array
    accepted: jax.Array
    accepted_iteration: jax.Array
    accepted_fraction: jax.Array
    kl: jax.Array
    actual_improvement: jax.Array
    expected_improvement_accepted: jax.Array
    backtracks: jax.Array


def conjugate_gradient(
    matvec: Callable[[jax.Array], jax.Array],
    b: jax.Array,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> tuple[jax.Array, CGInfo]:
    """Solve A x = b for a symmetric positive definite A given only ``matvec`` (v [P] -> A v [P]).

    Starts from x = 0 and runs at most ``iters`` iterations, stopping once the squared residual
    falls below ``residual_tol``. b: [P] -> x [P].

    Unlike the reference, the residual is also tested before the first iteration, so b ≈ 0
    returns x = 0 instead of dividing 0 by 0.
    """

    def keep_going(carry):
        i, _, _, _, _, rdotr, _ = carry
        return (i < iters) & (rdotr >= residual_tol)

    def iteration(carry):
        i, x, ax, r, p, rdotr, trace = carry
        ap = matvec(p)
        alpha = rdotr / jnp.dot(p, ap)
        x = x + alpha * p
        ax = ax + alpha * ap
        r = r - alpha * ap
        new_rdotr = jnp.dot(r, r)
        p = r + (new_rdotr / rdotr) * p
        return i + 1, x, ax, r, p, new_rdotr, trace.at[i + 1].set(new_rdotr)

    rdotr = jnp.dot(b, b)
    trace = jnp.zeros(iters + 1, b.dtype).at[0].set(rdotr)
    zero = jnp.zeros_like(b)
    init = (jnp.int32(0), zero, zero, b, b, rdotr, trace)
    n, x, ax, _, _, rdotr, trace = jax.lax.while_loop(keep_going, iteration, init)
    trace = jnp.where(jnp.arange(iters + 1) > n, rdotr, trace)
    return x, CGInfo(n, trace, ax)


def fisher_vector_product(
    kl_fn: Callable[[Any], jax.Array], params: Any, damping: float
) -> Callable[[jax.Array], jax.Array]:
    """The damped Hessian-vector product of ``kl_fn`` (params -> [] mean KL(π_old ‖ π_params))
    at ``params``, on the flat parameter vector: v [P] -> (H + damping·I) v [P].

    At θ = θ_old the Hessian of the KL is the Fisher matrix (for the true KL).
    """
    flat, unravel = ravel_pytree(params)
    # linearize runs the gradient's forward and backward passes once, so each of CG's products
    # costs one tangent pass only
    _, hvp = jax.linearize(jax.grad(lambda f: kl_fn(unravel(f))), flat)
    return lambda v: hvp(v) + damping * v


def gauss_newton_vector_product(
    output_fn: Callable[[Any], Any],
    kl_of_outputs: Callable[[Any], jax.Array],
    params: Any,
    damping: float,
) -> Callable[[jax.Array], jax.Array]:
    """The same damped product as ``fisher_vector_product``, as J^T H_out J v.

    output_fn: params -> the network's distribution parameters (a pytree, e.g. [B, D] means);
    kl_of_outputs: those outputs -> [] mean KL(π_old ‖ ·), with zero gradient at the old outputs.
    Where that gradient is zero the Hessian of the KL through the network is exactly
    J^T H_out J (the term with the network's own curvature vanishes), so one forward-mode and
    one reverse-mode pass through the network replace the forward-over-reverse pass.
    """
    flat, unravel = ravel_pytree(params)
    outputs, jacobian = jax.linearize(lambda f: output_fn(unravel(f)), flat)
    jacobian_transpose = jax.linear_transpose(jacobian, flat)
    _, output_hessian = jax.linearize(jax.grad(kl_of_outputs), outputs)

    def product(v):
        (jtv,) = jacobian_transpose(output_hessian(jacobian(v)))
        return jtv + damping * v

    return product


def trpo_step(
    params: Any,
    surrogate_fn: Callable[[Any], jax.Array],
    kl_fn: Callable[[Any], jax.Array],
    *,
    kl_threshold: float,
    cg_iters: int,
    cg_damping: float,
    ls_steps: int,
    backtrack_coef: float,
    accept_ratio: float,
    cg_residual_tol: float = 1e-10,
    evaluate_all: bool = True,
    fisher_product: Callable[[jax.Array], jax.Array] | None = None,
) -> tuple[Any, TRPOInfo]:
    """One TRPO step on any parameter pytree.

    surrogate_fn: params -> [] surrogate to maximize; kl_fn: params -> [] mean KL(π_old ‖ π_params)
    with π_old fixed at ``params``. Returns the new parameters (exactly ``params`` when no
    line-search candidate is accepted) and a ``TRPOInfo``. ``fisher_product``, if given, is the
    damped product to use instead of the Hessian-vector product of ``kl_fn``.
    ``evaluate_all`` evaluates every line-search candidate (for diagnostics); otherwise the
    search stops at the first accepted one, with the same result, and reports NaN for the
    candidates it did not try.
    """
    flat_old, unravel = ravel_pytree(params)

    def surrogate_flat(flat):
        return surrogate_fn(unravel(flat))

    def kl_flat(flat):
        return kl_fn(unravel(flat))

    surrogate_initial, g = jax.value_and_grad(surrogate_flat)(flat_old)
    fvp = fisher_product or fisher_vector_product(kl_fn, params, cg_damping)
    s, cg_info = conjugate_gradient(fvp, g, cg_iters, cg_residual_tol)
    # sᵀ(F + λI)s from CG's own products (the reference makes an 11th product for it): the
    # same in exact arithmetic, a product of ~4 forward passes fewer per agent
    shs = jnp.dot(s, cg_info.product)
    # s = 0 (a zero gradient) gives shs = 0: take no step rather than 0·inf
    positive = shs > 0
    step_size = jnp.where(
        positive, jnp.sqrt(2.0 * kl_threshold / jnp.where(positive, shs, 1.0)), 0.0
    )
    full_step = step_size * s
    expected = jnp.dot(g, full_step)

    fractions = backtrack_coef ** jnp.arange(ls_steps, dtype=flat_old.dtype)
    candidates = flat_old + fractions[:, None] * full_step

    def evaluate(flat):
        return surrogate_flat(flat), kl_flat(flat)

    def acceptable(surrogate, kl, fraction):
        improvement = surrogate - surrogate_initial
        return (
            (kl < kl_threshold)
            & (improvement / (expected * fraction) > accept_ratio)
            & (improvement > 0)
        )

    if evaluate_all:
        candidate_surrogate, candidate_kl = jax.vmap(evaluate)(candidates)
    else:
        # Try the candidates in order and stop at the first accepted one (usually the full
        # step): one network evaluation instead of ``ls_steps``. Untried entries stay NaN.
        def untried(carry):
            k, _, _, done = carry
            return (k < ls_steps) & ~done

        def try_next(carry):
            k, surrogates, kls, _ = carry
            surrogate, kl = evaluate(candidates[k])
            done = acceptable(surrogate, kl, fractions[k])
            return k + 1, surrogates.at[k].set(surrogate), kls.at[k].set(kl), done

        nan = jnp.full((ls_steps,), jnp.nan, flat_old.dtype)
        init = (jnp.zeros((), jnp.int32), nan, nan, jnp.zeros((), bool))
        _, candidate_surrogate, candidate_kl, _ = jax.lax.while_loop(untried, try_next, init)
    improvement = candidate_surrogate - surrogate_initial
    ok = acceptable(candidate_surrogate, candidate_kl, fractions)
    accepted = ok.any()
    first = jnp.argmax(ok)
    iteration = jnp.where(accepted, first, ls_steps).astype(jnp.int32)
    zero = jnp.zeros((), flat_old.dtype)
    new_flat = jnp.where(accepted, candidates[first], flat_old)
    info = TRPOInfo(
        surrogate_initial=surrogate_initial,
        g=g,
        cg_solution=s,
        cg_iterations=cg_info.iterations,
        cg_rdotr_trace=cg_info.rdotr_trace,
        shs=shs,
        step_size=step_size,
        expected_improvement=expected,
        candidate_kl=candidate_kl,
        candidate_improvement=improvement,
        candidate_accepted=ok,
        accepted=accepted,
        accepted_iteration=iteration,
        accepted_fraction=jnp.where(accepted, fractions[first], zero),
        kl=jnp.where(accepted, candidate_kl[first], zero),
        actual_improvement=jnp.where(accepted, improvement[first], zero),
        expected_improvement_accepted=expected * backtrack_coef ** iteration.astype(expected.dtype),
        backtracks=iteration,
    )
    return unravel(new_flat), info


def reference_categorical_kl(old: Categorical, new: Categorical) -> jax.Array:
    """HARL's stand-in for KL(old ‖ new): Σ_c (e^{Δ_c} − 1 − Δ_c) with
    Δ_c = log π_new(c) − log π_old(c), summed over all actions, unavailable ones included.
    [..., A] -> [...].

    Its Hessian at new = old is Σ_c ∇log π_c ∇log π_cᵀ, not weighted by π_c, so it is not the
    Fisher matrix; it exists for parity with the reference.
    """
    delta = new.log_probs - old.log_probs
    return (jnp.exp(delta) - 1.0 - delta).sum(-1)


def policy_kl(old: Gaussian | Categorical, new: Gaussian | Categorical, kind: KLKind) -> jax.Array:
    """Per-sample KL(old ‖ new) [...]: the exact one (``"true"``), or the reference's
    (``"reference"``: the approximation for a categorical, the exact KL for a Gaussian)."""
    if kind not in KL_KINDS:
        raise ValueError(f"unknown kl kind {kind!r}; valid choices: {', '.join(KL_KINDS)}")
    if kind == "reference" and isinstance(old, Categorical):
        return reference_categorical_kl(old, new)
    return old.kl(new)


def _surrogate_and_log_ratio(
    dist: Gaussian | Categorical, batch: ActorBatch, weight: jax.Array
) -> tuple[jax.Array, jax.Array]:
    log_ratio = dist.log_prob(batch.actions) - batch.old_log_prob
    surrogate = masked_mean(jnp.exp(log_ratio) * weight * batch.advantage, batch.active)
    return surrogate, log_ratio


def trpo_surrogate(
    params: Any, apply: PolicyApply, batch: ActorBatch, weight: jax.Array
) -> jax.Array:
    """L(θ) = Σ act·r(θ)·w·Â / Σ act with r the joint ratio against ``batch.old_log_prob``.
    weight: [B] -> []."""
    dist = apply(params, batch.obs, batch.action_mask)
    return _surrogate_and_log_ratio(dist, batch, weight)[0]


def make_trpo_step(
    apply: PolicyApply,
    *,
    kl_threshold: float,
    cg_iters: int,
    cg_damping: float,
    ls_steps: int,
    backtrack_coef: float,
    accept_ratio: float,
    kl: KLKind = "true",
) -> ActorStep:
    """Build the per-agent TRPO step (an ``ActorStep`` of one pass in one minibatch): it keeps
    no optimizer state (``init`` gives an empty one; whatever ``opt_state`` it is given is returned
    unchanged), and the learning rate is unused.

    The trust region is the unmasked mean over the B samples of KL(π_old ‖ π_θ), π_old being the
    policy at the incoming parameters; ``kl`` picks the exact KL or the reference's categorical
    approximation (``policy_kl``). Metrics, all scalars: policy_loss (−L after the step),
    entropy (masked mean, new policy), kl, backtracks, accepted (0/1), expected_improvement
    (``TRPOInfo.expected_improvement_accepted``), actual_improvement, grad_norm (‖g‖),
    adv_variance (of weight·Â over active samples, docs/algorithms.md, "The diagnostic"),
    clip_fraction (always 0, for the same keys as PPO) and approx_kl (E[(r − 1) − log r] after
    the step).
    """
    if kl not in KL_KINDS:
        raise ValueError(f"unknown kl kind {kl!r}; valid choices: {', '.join(KL_KINDS)}")

    def update(params, opt_state, batch: ActorBatch, weight: jax.Array, lr):
        del lr
        old = jax.lax.stop_gradient(apply(params, batch.obs, batch.action_mask))

        def kl_of_outputs(dist):
            # Re-normalizing categorical log-probs treats them as logits, whose KL gradient
            # is zero at the old policy (that of the log-probs themselves is not).
            if isinstance(dist, Categorical):
                dist = Categorical(jax.nn.log_softmax(dist.log_probs, axis=-1))
            return policy_kl(old, dist, kl).mean()

        def outputs(p):
            return apply(p, batch.obs, batch.action_mask)

        def mean_kl(p):
            return kl_of_outputs(outputs(p))

        new_params, info = trpo_step(
            params,
            lambda p: trpo_surrogate(p, apply, batch, weight),
            mean_kl,
            kl_threshold=kl_threshold,
            cg_iters=cg_iters,
            cg_damping=cg_damping,
            ls_steps=ls_steps,
            backtrack_coef=backtrack_coef,
            accept_ratio=accept_ratio,
            evaluate_all=False,
            fisher_product=gauss_newton_vector_product(outputs, kl_of_outputs, params, cg_damping),
        )
        dist = apply(new_params, batch.obs, batch.action_mask)
        surrogate, log_ratio = _surrogate_and_log_ratio(dist, batch, weight)
        ratio = jnp.exp(log_ratio)
        metrics = {
            "policy_loss": -surrogate,
            "entropy": masked_mean(dist.entropy(), batch.active),
            "kl": info.kl,
            "backtracks": info.backtracks,
            "accepted": info.accepted,
            "expected_improvement": info.expected_improvement_accepted,
            "actual_improvement": info.actual_improvement,
            "grad_norm": jnp.linalg.norm(info.g),
            "adv_variance": masked_variance(weight * batch.advantage, batch.active),
            "clip_fraction": 0.0,
            # the same estimator of KL(rollout ‖ new) as the PPO step
            "approx_kl": masked_mean(ratio - 1.0 - log_ratio, batch.active),
        }
        metrics = {name: jnp.asarray(value, jnp.float32) for name, value in metrics.items()}
        return new_params, opt_state, metrics

    return ActorStep(lambda params: (), update)
