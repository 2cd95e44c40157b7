"""Statistics across seeds: the interquartile mean (IQM), the mean, and stratified bootstrap
confidence intervals, computed with ``rliable`` (the ``report`` extra)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from lvmarl.analysis.runs import Group
from lvmarl.logging.metrics import column_name


class MissingExtra(ImportError):
    """An optional package is not installed; the message names the extra to install."""


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError:
        raise MissingExtra("plots and reports need rliable: pip install 'lvmarl[report]'") from None
    return library, metrics


@dataclass(frozen=True)
class Estimate:
    """IQM and mean of ``n`` samples, each with its bootstrap confidence interval."""

    n: int
    iqm: float
    iqm_low: float
    iqm_high: float
    mean: float
    mean_low: float
    mean_high: float


NAN_ESTIMATE = Estimate(0, *([math.nan] * 6))


def estimate(
    scores: np.ndarray,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    intervals: bool = True,
) -> Estimate:
    """IQM and mean of the finite entries of ``scores`` (one per seed), with percentile
    confidence intervals of ``reps`` stratified bootstrap resamples (``rliable``); with
    ``intervals=False`` the intervals are NaN (a bootstrap costs about a second). Missing
    values (NaN) are left out; no value at all gives NaNs."""
    scores = np.asarray(scores, dtype=float).reshape(-1)
    scores = scores[np.isfinite(scores)]
    if scores.size == 0:
        return NAN_ESTIMATE
    library, metrics = _rliable()
    if not intervals:
        column = scores[:, None]
        iqm, mean = float(metrics.aggregate_iqm(column)), float(metrics.aggregate_mean(column))
        return Estimate(int(scores.size), iqm, math.nan, math.nan, mean, math.nan, math.nan)

    def aggregate(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    # rliable's stratified bootstrap draws its resamples from NumPy's global generator (its
    # random_state reaches arch, which does not draw them), so that generator is seeded for
    # the call, for the same intervals on every run, and then put back as it was.
    saved = np.random.get_state()
    try:
        np.random.seed(seed)
        with warnings.catch_warnings():
            # arch warns that a RandomState is deprecated; rliable passes one regardless
            warnings.simplefilter("ignore", FutureWarning)
            points, intervals = library.get_interval_estimates(
                {"x": scores[:, None]},
                aggregate,
                reps=reps,
                confidence_interval_size=confidence,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(saved)
    point, interval = points["x"], intervals["x"]
    return Estimate(
        int(scores.size),
        float(point[0]),
        float(interval[0, 0]),
        float(interval[1, 0]),
        float(point[1]),
        float(interval[0, 1]),
        float(interval[1, 1]),
    )


@dataclass(frozen=True)
class Curve:
    """A group's learning curve: ``x`` and one estimate per point."""

    label: str
    x: np.ndarray
    estimates: list[Estimate]

    def series(self, name: str) -> np.ndarray:
        """One field of the estimates (``iqm``, ``iqm_low``, ...) along ``x``."""
        return np.array([getattr(e, name) for e in self.estimates])


def curve(
    group: Group,
    metric: str,
    x: str = "env_steps",
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    intervals: bool = True,
) -> Curve | None:
    """The IQM curve of ``metric`` over ``x`` across the group's seeds, at the x values that
    every seed logged (None when the group never logged ``metric``). Taking the common points
    keeps every estimate over the same seeds, so a run that stopped early cannot bend the
    curve. ``intervals=False`` skips the bootstrap (``estimate``)."""
    curves = [s.curve(metric, x) for s in group.samples]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    common = sorted(set.intersection(*(set(xs.tolist()) for xs, _ in curves)))
    estimates = []
    for point in common:
        values = np.array([ys[xs == point][-1] for xs, ys in curves])
        estimates.append(estimate(values, reps, confidence, seed, intervals))
    return Curve(group.label, np.array(common), estimates)


def finals(group: Group, metric: str) -> np.ndarray:
    """The last logged ``metric`` of every seed of the group (NaN for a seed that never
    logged it)."""
    return np.array([s.final(metric) for s in group.samples])


def position_columns(group: Group, metric: str = "adv_variance") -> list[str]:
    """The columns of ``metric`` by update position that the group's runs log, position 0 first
    (by default the weighted-advantage variance, ``adv_var_pos_k``); empty for a group that
    has no update positions (CoPPO) or does not log ``metric``."""
    names = set(group.columns())
    columns = []
    while (column := column_name(metric, "position", len(columns))) in names:
        columns.append(column)
    return columns


def tail_mean(values: np.ndarray, tail: float = 0.25) -> float:
    """The mean of the finite entries of ``values`` over their last ``tail`` fraction (at least
    one entry; NaN when none is finite): the "final" value of a noisy diagnostic."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    if not len(values):
        return math.nan
    count = max(1, int(math.ceil(tail * len(values))))
    return float(np.mean(values[-count:]))


def tail_means(group: Group, column: str, tail: float = 0.25) -> np.ndarray:
    """Per seed, ``tail_mean`` of ``column`` over its logged iterations."""
    return np.array([tail_mean(sample.column(column), tail) for sample in group.samples])
