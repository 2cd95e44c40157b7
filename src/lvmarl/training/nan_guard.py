"""The NaN guard: after every chunk, a seed whose losses, gradient norms or learner state are
not finite is stopped. It keeps its state from before the chunk (its last good one) and gets no
more metrics rows; the other seeds go on unchanged, since seeds never mix inside the compiled
programs."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.logging.metrics import column_name

# Metrics whose non-finite value stops a seed: losses and gradient norms (by agent, or a scalar),
# in the order a message names them when several turn non-finite in the same iteration.
CHECKED_METRICS = (("policy_loss", "agent"), ("grad_norm", "agent"), ("critic_loss", None))


class StoppedSeed(NamedTuple):
    """A seed the guard stopped: ``entry`` for the run's records (index, seed, iteration,
    reason) and the message that says so."""

    entry: dict[str, Any]
    message: str


def seed_finite(tree: Any) -> np.ndarray:
    """[S] bool: every floating-point leaf of a stacked state tree is finite, per seed."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]
    seeds = leaves[0].shape[0]
    ok = np.ones((seeds,), bool)
    for leaf in leaves:
        if np.issubdtype(leaf.dtype, np.floating):
            ok &= np.isfinite(leaf.reshape(seeds, -1)).all(axis=1)
    return ok


def hold_stopped(stopped: np.ndarray, new: Any, old: Any) -> Any:
    """``new`` (a state stacked over seeds) with the ``stopped`` seeds' slices from ``old``."""

    def pick(n, o):
        n, o = np.asarray(n), np.asarray(o)
        return np.where(stopped.reshape((-1,) + (1,) * (n.ndim - 1)), o, n)

    return jax.device_put(jax.tree.map(pick, jax.device_get(new), jax.device_get(old)))


def first_nonfinite(metrics: UpdateMetrics, s: int) -> tuple[int, str, float] | None:
    """(index in the chunk, column name, value) of seed ``s``'s first non-finite checked
    metric, or None. metrics: [S, iterations, ...]."""
    found = None
    for name, by in CHECKED_METRICS:
        group = metrics.scalars if by is None else metrics.by_agent
        if name not in group:
            continue
        values = np.asarray(group[name][s])
        flat = values.reshape(values.shape[0], -1)
        bad = np.argwhere(~np.isfinite(flat))
        if len(bad) == 0:
            continue
        i, k = (int(v) for v in bad[0])
        if found is None or i < found[0]:
            found = (i, column_name(name, by, k), float(flat[i, k]))
    return found


def check_seeds(
    metrics: UpdateMetrics,
    finite: np.ndarray,
    running: np.ndarray,
    seeds: list[int],
    start: int,
    end: int,
) -> list[StoppedSeed]:
    """The ``running`` seeds [S] to stop after the chunk of iterations ``start + 1 .. end``:
    those with a non-finite checked metric in ``metrics`` [S, iterations, ...] or a learner
    state that is not ``finite`` [S]."""
    found_stopped = []
    for s, seed in enumerate(seeds):
        if not running[s]:
            continue
        found = first_nonfinite(metrics, s)
        if found is not None:
            i, column, value = found
            reason = f"{column} is {value} at iteration {start + i + 1}"
        elif not finite[s]:
            reason = f"its parameters or optimizer state are not finite after iteration {end}"
        else:
            continue
        entry = {"index": s, "seed": seed, "iteration": start, "reason": reason}
        message = (
            f"lvmarl: seed {seed} stopped: {reason}; its last good state (iteration {start}) "
            "is kept and the other seeds go on"
        )
        found_stopped.append(StoppedSeed(entry, message))
    return found_stopped
