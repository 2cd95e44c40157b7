"""What an update reports: ``UpdateMetrics``, and how each metric is reduced over the
epoch×minibatch updates of one iteration (``REDUCTIONS``).

A metric is filed by what its index means, never by its name: a scalar, a vector [N] by update
position (position k of the iteration's order, ``order`` [N] naming the agent at each), or a
vector [N] by agent id. A metric an algorithm does not compute is absent: the simultaneous
schemes have no previous agents' weight, CoPPO has no update order. ``metrics.csv`` names the
columns from these fields, in one place (``lvmarl.logging.metrics``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

Reduction = Literal["mean", "max"]

# How each metric of one actor step (and the weight statistics beside it) becomes the
# iteration's value when a scheme makes several updates: the largest weight or factor any
# update saw stays the largest; everything else is averaged.
REDUCTIONS: dict[str, Reduction] = {
    # every actor step (PPO, TRPO, CoPPO)
    "policy_loss": "mean",
    "entropy": "mean",
    "clip_fraction": "mean",
    "approx_kl": "mean",
    "grad_norm": "mean",
    "adv_variance": "mean",
    # the TRPO step
    "kl": "mean",
    "backtracks": "mean",
    "accepted": "mean",
    "expected_improvement": "mean",
    "actual_improvement": "mean",
    # the previous agents' weight min(M, c) (or CoPPO's s_m) and the factor M behind it
    "weight_mean": "mean",
    "weight_max": "max",
    "factor_mean": "mean",
    "factor_max": "max",
}

# The actor-step metrics that a scheme with an update order reports by agent id (what each
# agent's own policy did); the others (the weight, its variance, the trust region's own
# numbers) stay by update position, the paper's diagnostics.
BY_AGENT = frozenset({"policy_loss", "entropy", "clip_fraction", "approx_kl", "grad_norm"})


class UpdateMetrics(NamedTuple):
    """One update's metrics (leading axes such as [S] seeds or [T] iterations may precede).

    scalars: name -> []; by_position: name -> [N], entry k at update position k, with
    ``order`` [N] the agent id at each position; by_agent: name -> [N], entry i of agent i.
    """

    scalars: dict[str, jax.Array]
    by_position: dict[str, jax.Array]
    by_agent: dict[str, jax.Array]


def reduce_updates(
    metrics: Mapping[str, jax.Array], axes: tuple[int, ...] = (0, 1)
) -> dict[str, jax.Array]:
    """Reduce metrics stacked over updates ([epochs, minibatches, ...] by default) by their
    declared ``REDUCTIONS``; a metric with no declaration is a KeyError."""
    reduce = {"mean": jnp.mean, "max": jnp.max}
    return {name: reduce[REDUCTIONS[name]](value, axis=axes) for name, value in metrics.items()}


def by_order(metrics: Mapping[str, jax.Array], order: jax.Array) -> UpdateMetrics:
    """Metrics [N] indexed by update position, filed: those of ``BY_AGENT`` scattered to agent
    ids (entry ``order[k]`` gets position k's value), the rest by position, with ``order``."""
    by_agent = {
        name: jnp.zeros_like(value).at[order].set(value)
        for name, value in metrics.items()
        if name in BY_AGENT
    }
    by_position = {name: value for name, value in metrics.items() if name not in BY_AGENT}
    return UpdateMetrics({}, {**by_position, "order": order}, by_agent)
