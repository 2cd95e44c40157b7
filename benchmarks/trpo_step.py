"""Where one agent's TRPO step spends its time, printed as JSON.

At the paper's MPE shapes (4,000 samples, observation 18, 5 continuous action dimensions, the
128×128 actor with its LayerNorms) by default, all in one process and interleaved, so that the
machine's drift moves every number alike:

- ``step_ms``: ``make_trpo_step``'s update at hatrpo's default settings, with ``cg_iters`` 10
  (the reference's) and 1; their difference gives ``per_cg_iteration_ms`` (one Gauss-Newton
  product and CG's vector work) and ``outside_cg_ms`` (the gradient, the linearization, the
  line search and the metrics);
- ``product_ms``: one damped Gauss-Newton product J^T H J v + λv alone, from 11 against 1
  products after one linearization;
- ``forward_ms`` and ``forward_backward_ms``: the actor's forward pass and its gradient on the
  same samples, the units in which the step's cost is counted (``*_in_forward_passes``);
- ``dots_ms``: the bare matrix products of the 128×128 layer in the layouts a product uses
  (``forward``: [B, H]·[H, H], as in a forward pass, J v and an input gradient;
  ``weight_gradient``: [B, H]ᵀ·[B, H], contracting the sample axis, as in Jᵀ u and every
  backward pass) and ``product_dots_bound_ms``, the four products of that layer one
  Gauss-Newton product needs: J v's two and Jᵀ u's input gradient in the forward layout, Jᵀ u's
  weight gradient in the other.

    python benchmarks/trpo_step.py [--samples 4000] [--obs 18] [--actions 5] [--hidden 128,128]
        [--discrete] [--repeats 20]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path


def _interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median milliseconds of each zero-argument function, timed in turns."""
    import jax

    for fn in fns.values():
        jax.block_until_ready(fn())
    seconds = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            seconds[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) * 1e3 for name, values in seconds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=4000)
    parser.add_argument("--obs", type=int, default=18)
    parser.add_argument("--actions", type=int, default=5)
    parser.add_argument("--hidden", default="128,128")
    parser.add_argument("--discrete", action="store_true")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from lvmarl.algorithms import trpo
    from lvmarl.algorithms.types import ActorBatch
    from lvmarl.config.train import make_config
    from lvmarl.networks.mlp import Actor

    # the TRPO settings of an hatrpo run (the reference's); cg_iters is varied below
    config = make_config(algo="hatrpo", progress=False)

    hidden = tuple(int(h) for h in args.hidden.split(","))
    b = args.samples
    actor = Actor(hidden=hidden, action_dim=args.actions, discrete=args.discrete)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(keys[0], (b, args.obs))
    mask = jnp.ones((b, args.actions))
    params = actor.init(keys[1], obs, mask)
    old = actor.apply(params, obs, mask)
    actions = old.sample(keys[2])
    batch = ActorBatch(
        obs, mask, actions, old.log_prob(actions), jax.random.normal(keys[3], (b,)), jnp.ones(b)
    )
    weight = jnp.ones(b)

    def outputs(p):
        return actor.apply(p, obs, mask)

    def step_with(cg_iters):
        step = trpo.make_trpo_step(
            actor.apply,
            kl_threshold=config.kl_threshold,
            cg_iters=cg_iters,
            cg_damping=config.cg_damping,
            ls_steps=config.ls_steps,
            backtrack_coef=config.backtrack_coef,
            accept_ratio=config.accept_ratio,
        )
        run = jax.jit(lambda p: step.update(p, (), batch, weight, 0.0)[0])
        return lambda: run(params)

    def products(count):
        def run(p):
            def kl_of_outputs(dist):
                if args.discrete:
                    dist = type(dist)(jax.nn.log_softmax(dist.log_probs, axis=-1))
                return trpo.policy_kl(old, dist, "true").mean()

            product = trpo.gauss_newton_vector_product(outputs, kl_of_outputs, p, config.cg_damping)
            start = ravel_pytree(p)[0]
            return jax.lax.fori_loop(0, count, lambda _, v: product(v) * 1e-3, start)

        compiled = jax.jit(run)
        return lambda: compiled(params)

    def network_sum(p):
        dist = outputs(p)
        leaf = dist.log_probs if args.discrete else dist.mean
        return leaf.sum()

    forward = jax.jit(network_sum)
    gradient = jax.jit(jax.grad(network_sum))

    width = hidden[-1]
    x = jax.random.normal(keys[0], (b, width))
    w = jax.random.normal(keys[1], (width, width)) * 0.05
    loops = 20

    def dot_loop(kind):
        def body(i, carry):
            scale = 1.0 + 1e-7 * i.astype(jnp.float32)
            if kind == "forward":
                return carry + ((x * scale) @ w).sum()
            return carry + ((x * scale).T @ x).sum()

        compiled = jax.jit(lambda: jax.lax.fori_loop(0, loops, body, jnp.float32(0)))
        return compiled

    ms = _interleaved(
        {
            "step_10": step_with(10),
            "step_1": step_with(1),
            "products_11": products(11),
            "products_1": products(1),
            "forward": lambda: forward(params),
            "forward_backward": lambda: gradient(params),
            "dot_forward": dot_loop("forward"),
            "dot_weight_gradient": dot_loop("weight_gradient"),
        },
        args.repeats,
    )
    per_cg = (ms["step_10"] - ms["step_1"]) / 9
    product = (ms["products_11"] - ms["products_1"]) / 10
    dots = {
        "forward": ms["dot_forward"] / loops,
        "weight_gradient": ms["dot_weight_gradient"] / loops,
    }
    sys.path.insert(0, str(Path(__file__).parent))
    from provenance import header, publish

    result = {
        **header("trpo_step"),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "shapes": {
            "samples": b,
            "obs": args.obs,
            "actions": args.actions,
            "hidden": list(hidden),
            "discrete": args.discrete,
        },
        "step_ms": round(ms["step_10"], 2),
        "step_cg_1_ms": round(ms["step_1"], 2),
        "per_cg_iteration_ms": round(per_cg, 2),
        "outside_cg_ms": round(ms["step_10"] - 10 * per_cg, 2),
        "product_ms": round(product, 2),
        "forward_ms": round(ms["forward"], 2),
        "forward_backward_ms": round(ms["forward_backward"], 2),
        "step_in_forward_passes": round(ms["step_10"] / ms["forward"], 1),
        "product_in_forward_passes": round(product / ms["forward"], 1),
        "dots_ms": {name: round(value, 3) for name, value in dots.items()},
        "product_dots_bound_ms": round(3 * dots["forward"] + dots["weight_gradient"], 2),
    }
    publish(result, args.out, indent=2)


if __name__ == "__main__":
    main()
