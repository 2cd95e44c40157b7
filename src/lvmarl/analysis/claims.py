"""The paper's claims, each beside a rule that judges it from the reduced data
(``lvmarl.analysis.results_data``): the one table behind docs/results.md.

A claim names the panels it reads (experiment and panel of ``lvmarl experiment NAME
budget=cpu``), the commands that train them, and a ``judge`` that turns their data into a
``Finding``: the measured numbers (IQM over seeds with 95% stratified bootstrap intervals, as
``lvmarl report`` computes them), a verdict and its reason. The verdict rules are written here,
before the numbers, and applied as they are; a claim whose panels are missing is "not run".
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from lvmarl.analysis.results_data import PanelData
from lvmarl.analysis.stats import Estimate, estimate

AGREES, PARTLY, DISAGREES, NOT_RUN = "agrees", "partly", "disagrees", "not run"
# "Near 1" for clip-HAPPO's variance, and the growth that counts as HAPPO's variance growing.
NEAR_ONE = 2.0
GROWTH = 10.0


@dataclass(frozen=True)
class Source:
    """One panel of one experiment at budget=cpu."""

    experiment: str
    panel: str

    @property
    def folder(self) -> str:
        return f"{self.experiment}/{self.panel}"


Evidence = Mapping[Source, PanelData]


@dataclass(frozen=True)
class Finding:
    """What the data show for a claim: markdown ``lines`` (tables of numbers), the verdict and
    why."""

    verdict: str
    reason: str
    lines: tuple[str, ...] = ()


@dataclass(frozen=True)
class Claim:
    """One claim of the paper: where it is (``figure``), what it says (``paper``), the panels
    behind it, the commands that train them, the figure kind that shows them, the reasons a
    difference is expected (``caveats``) and the rule that judges it."""

    key: str
    title: str
    figure: str
    paper: str
    sources: tuple[Source, ...]
    commands: tuple[str, ...]
    plot: str
    judge: Callable[[Evidence], Finding]
    tier: int = 1
    caveats: str = ""


# -- numbers ------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4096)
def _estimate(values: tuple[float, ...]) -> Estimate:
    """``estimate`` of the finite ``values`` (the same values, the same bootstrap: cached)."""
    return estimate(np.array(values, float))


def _finite(values: np.ndarray) -> tuple[float, ...]:
    values = np.asarray(values, float).reshape(-1)
    return tuple(float(v) for v in values[np.isfinite(values)])


def iqm_text(values: np.ndarray, digits: int = 3) -> str:
    """IQM over seeds with its 95% bootstrap interval; a single seed is its value."""
    values = _finite(values)
    if not values:
        return "–"
    if len(values) == 1:
        return f"{_g(values[0], digits)} (1 seed)"
    e = _estimate(values)
    return f"{_g(e.iqm, digits)} [{_g(e.iqm_low, digits)}, {_g(e.iqm_high, digits)}]"


def iqm(values: np.ndarray) -> float:
    values = _finite(values)
    return math.nan if not values else _estimate(values).iqm


def interval(values: np.ndarray) -> tuple[float, float]:
    """The 95% bootstrap interval of the IQM (the value itself for one seed)."""
    values = _finite(values)
    if not values:
        return (math.nan, math.nan)
    if len(values) == 1:
        return (values[0], values[0])
    e = _estimate(values)
    return (e.iqm_low, e.iqm_high)


def _g(value: float, digits: int = 3) -> str:
    if not math.isfinite(value):
        return "–"
    if abs(value) >= 1e5:
        return f"{value:.2e}"
    return f"{value:.{digits}g}" if abs(value) < 1000 else f"{value:.0f}"


def table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _run(data: PanelData, **where) -> str | None:
    found = data.run_ids(**where)
    return found[0] if found else None


def final_metric(data: PanelData, run: str) -> tuple[str, np.ndarray]:
    """The evaluation statistic of a run: the win rate on tasks with wins, else the return."""
    wins = data.final(run, "final_eval_win_rate")
    if wins.size:
        return "eval_win_rate", wins
    return "eval_return", data.final(run, "final_eval_return")


def _missing(claim_sources: tuple[Source, ...], evidence: Evidence) -> list[Source]:
    return [s for s in claim_sources if s not in evidence]


def overlaps(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


# -- the rules ----------------------------------------------------------------------------------


def position_maxima(data: PanelData, run: str) -> np.ndarray:
    """[seeds, positions]: each position's maximum weighted-advantage variance over training."""
    names = data.by_position(run, "max", "adv_variance")
    return np.stack([data.final(run, n) for n in names], axis=1) if names else np.zeros((0, 0))


def judge_variance(sources: tuple[Source, ...], paper_maxima: Mapping[str, str]):
    """HAPPO's maximum variance grows with the position (its last position's maximum is at
    least ``GROWTH``) while clip-HAPPO's stays near 1 (at most ``NEAR_ONE`` at every position),
    task by task; agrees when every task run does both, partly when some do."""

    def judge(evidence: Evidence) -> Finding:
        rows, held, tried = [], 0, 0
        for source in sources:
            data = evidence.get(source)
            if data is None:
                continue
            happo, clip = _run(data, algo="happo"), _run(data, algo="clip_happo")
            if happo is None or clip is None:
                continue
            tried += 1
            h, c = position_maxima(data, happo), position_maxima(data, clip)
            h_last, c_top = iqm(h[:, -1]), iqm(c.max(axis=1))
            ok = h_last >= GROWTH and c_top <= NEAR_ONE
            held += ok
            rows.append(
                (
                    source.panel,
                    str(h.shape[0]),
                    iqm_text(h[:, -1]),
                    iqm_text(h.max(axis=1)),
                    iqm_text(c[:, -1]),
                    iqm_text(c.max(axis=1)),
                    paper_maxima.get(source.panel, "–"),
                    "yes" if ok else "no",
                )
            )
        if not tried:
            return Finding(NOT_RUN, "none of its panels has been trained yet")
        header = (
            "task",
            "seeds",
            "HAPPO, last position",
            "HAPPO, largest",
            "clip-HAPPO, last position",
            "clip-HAPPO, largest",
            "paper, HAPPO's maximum",
            "holds",
        )
        verdict = AGREES if held == tried == len(sources) else PARTLY if held else DISAGREES
        reason = (
            f"holds on {held} of {tried} task(s) run (HAPPO's last position reaches at least "
            f"{GROWTH:g} and clip-HAPPO stays at most {NEAR_ONE:g})"
        )
        if tried < len(sources):
            reason += f"; {len(sources) - tried} task(s) not run yet"
            verdict = PARTLY if held else verdict
        lines = [
            "Maximum over training of the weighted-advantage variance (`adv_var_pos_k`), IQM "
            "over seeds [95% bootstrap CI]:",
            "",
            *table(header, rows),
        ]
        return Finding(verdict, reason, tuple(lines))

    return judge


def _compare(evidence: Evidence, groups: list[tuple[str, Source, dict]]) -> list[tuple]:
    """(label, statistic name, values, interval) of each group's final evaluation."""
    out = []
    for label, source, where in groups:
        data = evidence.get(source)
        run = None if data is None else _run(data, **where)
        if run is None:
            continue
        metric, values = final_metric(data, run)
        out.append((label, metric, values, interval(values)))
    return out


def _final_table(found: list[tuple]) -> list[str]:
    metric = found[0][1] if found else "eval_return"
    rows = [(label, str(len(v)), iqm_text(v)) for label, _, v, _ in found]
    return [
        f"Final `{metric}` (the last evaluation), IQM over seeds [95% bootstrap CI]:",
        "",
        *table(("run", "seeds", metric), rows),
    ]


def judge_threads(variance: Source, threads: Source) -> Callable[[Evidence], Finding]:
    """At 10 and 5 environments, clip-HAPPO's final return against HAPPO's (higher IQM wins);
    agrees when clip-HAPPO wins at both, partly at one, disagrees at none."""

    def judge(evidence: Evidence) -> Finding:
        groups = []
        for n in (20, 10, 5):
            source = variance if n == 20 else threads
            for algo in ("clip_happo", "happo"):
                groups.append((f"{algo} n_envs={n}", source, {"algo": algo, "n_envs": n}))
        found = {label: (values, ci) for label, _, values, ci in _compare(evidence, groups)}
        settings = [
            n for n in (10, 5) if f"clip_happo n_envs={n}" in found and f"happo n_envs={n}" in found
        ]
        if not settings:
            return Finding(NOT_RUN, "the runs with 10 and 5 environments have not been trained yet")
        wins, notes = 0, []
        for n in settings:
            clip, happo = found[f"clip_happo n_envs={n}"], found[f"happo n_envs={n}"]
            won = iqm(clip[0]) > iqm(happo[0])
            wins += won
            apart = "" if overlaps(clip[1], happo[1]) else ", intervals apart"
            notes.append(f"{n} envs: {'clip-HAPPO' if won else 'HAPPO'} higher{apart}")
        verdict = AGREES if wins == len(settings) == 2 else PARTLY if wins else DISAGREES
        lines = _final_table(_compare(evidence, groups))
        lines += ["", "Maximum over training of the last position's variance:", ""]
        rows = []
        for label, source, where in groups:
            data = evidence.get(source)
            run = None if data is None else _run(data, **where)
            if run is not None:
                rows.append((label, iqm_text(position_maxima(data, run)[:, -1])))
        lines += table(("run", "last position's maximum variance"), rows)
        return Finding(verdict, "; ".join(notes), tuple(lines))

    return judge


def judge_negligible(sources: tuple[Source, ...], algos: tuple[str, ...]):
    """The differences are negligible: on each task every algorithm's 95% interval overlaps
    the best algorithm's; agrees when that holds on every task, partly on some."""

    def judge(evidence: Evidence) -> Finding:
        lines, held, tried = [], 0, 0
        for source in sources:
            found = _compare(evidence, [(a, source, {"algo": a}) for a in algos])
            if not found:
                continue
            tried += 1
            best = max(found, key=lambda f: iqm(f[2]))
            apart = [f[0] for f in found if not overlaps(f[3], best[3])]
            held += not apart
            lines += [f"**{source.panel}** (best: {best[0]}; apart from it: "
                      f"{', '.join(apart) or 'none'})", "", *_final_table(found), ""]  # fmt: skip
        if not tried:
            return Finding(NOT_RUN, "none of its panels has been trained yet")
        verdict = AGREES if held == tried == len(sources) else PARTLY if held else DISAGREES
        reason = f"every interval overlaps the best one's on {held} of {tried} task(s) run"
        if tried < len(sources):
            reason += f"; {len(sources) - tried} task(s) not run yet"
        return Finding(verdict, reason, tuple(lines))

    return judge


def judge_best(
    source: Source, algos: tuple[str, ...], pairs: tuple[tuple[str, str], ...], best: str
):
    """``best`` is best or level with the best (its interval overlaps the best's), and in each
    pair the first beats the second (higher IQM); agrees when all hold, partly when some do."""

    def judge(evidence: Evidence) -> Finding:
        found = _compare(evidence, [(a, source, {"algo": a}) for a in algos])
        by = {f[0]: f for f in found}
        if best not in by or len(found) < 2:
            return Finding(NOT_RUN, "its runs have not all been trained yet")
        top = max(found, key=lambda f: iqm(f[2]))
        checks = [(f"{best} best or level with the best ({top[0]})", overlaps(by[best][3], top[3]))]
        for a, b in pairs:
            if a in by and b in by:
                checks.append((f"{a} above {b}", iqm(by[a][2]) > iqm(by[b][2])))
        missing = [a for a in algos if a not in by]
        if missing:
            # the claim compares all of them: what was run is shown, no verdict is drawn
            reason = f"not run yet: {', '.join(missing)} (the runs that exist are below)"
            return Finding(NOT_RUN, reason, tuple(_final_table(found)))
        held = sum(ok for _, ok in checks)
        verdict = AGREES if held == len(checks) else PARTLY if held else DISAGREES
        reason = "; ".join(f"{text}: {'yes' if ok else 'no'}" for text, ok in checks)
        return Finding(verdict, reason, tuple(_final_table(found)))

    return judge


def judge_fixed_order(random: Source, fixed: Source) -> Callable[[Evidence], Finding]:
    """Few differences between a fixed and a random order (each algorithm's intervals overlap),
    and HAPPO's later positions keep a higher variance than clip-HAPPO's under a fixed order."""

    def judge(evidence: Evidence) -> Finding:
        groups = [
            (f"{a} {'fixed' if f else 'random'} order", fixed if f else random,
             {"algo": a, "fixed_order": f})
            for a in ("clip_happo", "happo")
            for f in (False, True)
        ]  # fmt: skip
        found = {f[0]: f for f in _compare(evidence, groups)}
        if "happo fixed order" not in found or "clip_happo fixed order" not in found:
            return Finding(NOT_RUN, "the fixed-order runs have not been trained yet")
        checks = []
        for a in ("clip_happo", "happo"):
            r, f = found.get(f"{a} random order"), found.get(f"{a} fixed order")
            if r is not None:
                checks.append((f"{a}: fixed and random order level", overlaps(r[3], f[3])))
        data = evidence[fixed]
        h = position_maxima(data, _run(data, algo="happo", fixed_order=True))
        c = position_maxima(data, _run(data, algo="clip_happo", fixed_order=True))
        checks.append(("HAPPO's last position above clip-HAPPO's", iqm(h[:, -1]) > iqm(c[:, -1])))
        held = sum(ok for _, ok in checks)
        verdict = AGREES if held == len(checks) else PARTLY if held else DISAGREES
        lines = _final_table(list(found.values()))
        lines += ["", "Fixed order, maximum over training of the variance at each position:", ""]
        lines += table(
            ("run", "last position", "largest"),
            [("happo", iqm_text(h[:, -1]), iqm_text(h.max(axis=1))),
             ("clip_happo", iqm_text(c[:, -1]), iqm_text(c.max(axis=1)))],
        )  # fmt: skip
        reason = "; ".join(f"{text}: {'yes' if ok else 'no'}" for text, ok in checks)
        return Finding(verdict, reason, tuple(lines))

    return judge


def judge_sharing(source: Source, algos: tuple[str, ...]) -> Callable[[Evidence], Finding]:
    """With one shared actor, clip-HAPPO is level with the best (intervals overlap), and HAPPO's
    spread over seeds is the largest (the paper's instability)."""

    def judge(evidence: Evidence) -> Finding:
        found = _compare(evidence, [(a, source, {"algo": a}) for a in algos])
        by = {f[0]: f for f in found}
        if "clip_happo" not in by or "happo" not in by:
            return Finding(NOT_RUN, "its runs have not been trained yet")
        top = max(found, key=lambda f: iqm(f[2]))
        spread = {f[0]: float(np.ptp(f[2])) if len(f[2]) else math.nan for f in found}
        checks = [
            (f"clip_happo level with the best ({top[0]})", overlaps(by["clip_happo"][3], top[3])),
            ("happo's spread over seeds the largest", max(spread, key=spread.get) == "happo"),
        ]
        held = sum(ok for _, ok in checks)
        verdict = AGREES if held == len(checks) else PARTLY if held else DISAGREES
        spreads = [(k, _g(v)) for k, v in spread.items()]
        lines = _final_table(found) + [
            "",
            *table(("run", "spread over seeds (max − min)"), spreads),
        ]
        reason = "; ".join(f"{text}: {'yes' if ok else 'no'}" for text, ok in checks)
        return Finding(verdict, reason, tuple(lines))

    return judge


def judge_unstable(source: Source) -> Callable[[Evidence], Finding]:
    """HAPPO's ratio-product factor and last-position variance exceed clip-HAPPO's."""

    def judge(evidence: Evidence) -> Finding:
        data = evidence.get(source)
        happo = None if data is None else _run(data, algo="happo")
        clip = None if data is None else _run(data, algo="clip_happo")
        if happo is None or clip is None:
            return Finding(NOT_RUN, "its runs have not been trained yet")
        rows, checks = [], []
        for label, run in (("happo", happo), ("clip_happo", clip)):
            names = data.by_position(run, "max", "factor_max")
            factor = np.stack([data.final(run, n) for n in names], 1).max(axis=1)
            rows.append((label, iqm_text(position_maxima(data, run)[:, -1]), iqm_text(factor),
                         iqm_text(final_metric(data, run)[1])))  # fmt: skip
        h, c = position_maxima(data, happo), position_maxima(data, clip)
        checks.append(("HAPPO's last position above clip-HAPPO's", iqm(h[:, -1]) > iqm(c[:, -1])))
        verdict = AGREES if all(ok for _, ok in checks) else DISAGREES
        lines = table(
            ("run", "last position's maximum variance", "largest factor", "final eval"), rows
        )
        reason = "; ".join(f"{text}: {'yes' if ok else 'no'}" for text, ok in checks)
        return Finding(verdict, reason, tuple(lines))

    return judge


def judge_theory(evidence: Evidence) -> Finding:
    """Proposition 1: the raw weight's variance grows with the position (last at least
    ``GROWTH`` times the first) while the clipped one's does not grow; Theorem 2: the mean Nash
    gap falls as O(1/sqrt(K)) (fitted log-log slope at most -0.45) in every game."""
    prop1 = evidence.get(Source("paper/theory", "prop1"))
    converge = {
        s.panel: d
        for s, d in evidence.items()
        if s.experiment == "paper/theory" and s.panel != "prop1"
    }
    if prop1 is None or not converge:
        return Finding(NOT_RUN, "the theory jobs have not been run")
    raw = np.array([r["variance"] for r in prop1.runs])
    clipped = np.array([r["variance_clipped"] for r in prop1.runs])
    grows = raw[-1] >= GROWTH * raw[0] and clipped[-1] <= clipped[0]
    slopes = {job: d.runs[0]["fitted_slope"] for job, d in sorted(converge.items())}
    falls = all(s <= -0.45 for s in slopes.values())
    lines = table(
        ("position m", "variance, raw weight", "variance, clipped weight"),
        [(f"{r['position']:g}", _g(r["variance"]), _g(r["variance_clipped"])) for r in prop1.runs],
    )
    lines += ["", *table(("game", "fitted slope of log mean Nash gap against log K"),
                         [(job, f"{s:.3f}") for job, s in slopes.items()])]  # fmt: skip
    verdict = AGREES if grows and falls else PARTLY if grows or falls else DISAGREES
    reason = (
        f"Proposition 1: variance {_g(raw[0])} -> {_g(raw[-1])} raw, {_g(clipped[0])} -> "
        f"{_g(clipped[-1])} clipped; Theorem 2: slopes "
        + ", ".join(f"{s:.2f}" for s in slopes.values())
    )
    return Finding(verdict, reason, tuple(lines))


# -- the table ----------------------------------------------------------------------------------


def _cmd(name: str, panels: str = "") -> str:
    return f"lvmarl experiment {name} budget=cpu workers=2" + (
        f" panels={panels}" if panels else ""
    )


VARIANCE_TASKS = ("HalfCheetah-6x1", "Walker2d-6x1", "Ant-8x1", "Humanoid-17x1")
_V = tuple(Source("paper/variance", t) for t in VARIANCE_TASKS)
_HC = Source("paper/variance", "HalfCheetah-6x1")
MPE_TASKS = ("simple_spread", "simple_reference", "simple_speaker_listener")
SEVEN = ("clip_happo", "happo", "clip_hatrpo", "hatrpo", "mappo", "ippo", "coppo")
GYM = ("Gymnasium's v5 MuJoCo models against the paper's v2; 1e6 steps and 2 seeds against "
       "the paper's 1e7")  # fmt: skip

CLAIMS: tuple[Claim, ...] = (
    Claim(
        key="variance",
        title="HAPPO's weighted-advantage variance grows with the update position; "
        "clip-HAPPO's stays near 1",
        figure="Figs. 1, 5, 6",
        paper=(
            "The variance of HAPPO's weighted advantage grows exponentially with the agent's "
            "position in the update order; its maximum reaches about 10¹ on Walker2d-6x1, 10² on "
            "Ant-8x1 and HalfCheetah-6x1, and more than 10⁶ on Humanoid-17x1, while clip-HAPPO's "
            "stays around 1 (§4.3, Figs. 5-6; Fig. 1)."
        ),
        sources=_V,
        commands=(_cmd("paper/variance"),),
        plot="variance",
        judge=judge_variance(
            _V,
            {
                "Walker2d-6x1": "≈ 10¹",
                "Ant-8x1": "≈ 10²",
                "HalfCheetah-6x1": "≈ 10²",
                "Humanoid-17x1": "> 10⁶",
            },
        ),  # fmt: skip
        caveats=GYM + "; Humanoid-17x1 at 5e5 steps and 1 seed.",
    ),
    Claim(
        key="threads",
        title="With fewer rollout threads clip-HAPPO keeps ahead of HAPPO",
        figure="Fig. 7, Figs. 10-11",
        paper=(
            "With half the rollout threads (10) clip-HAPPO beats HAPPO in 5 of 6 MaMuJoCo tasks, "
            "with a quarter (5) in 4 of 6; HAPPO is ahead only on HalfCheetah-6x1 with 5 threads "
            "(appendix C)."
        ),
        sources=(_HC, Source("paper/threads", "HalfCheetah-6x1")),
        commands=(_cmd("paper/variance", "HalfCheetah-6x1"), _cmd("paper/threads")),
        plot="curves",
        judge=judge_threads(_HC, Source("paper/threads", "HalfCheetah-6x1")),
        caveats=GYM + "; one task of the paper's six.",
    ),
    Claim(
        key="mpe",
        title="MPE: the differences between the algorithms are negligible",
        figure="Fig. 4",
        paper=(
            "On the three continuous MPE tasks clip-HAPPO is best on 2 of 3 and HATRPO / "
            "clip-HATRPO on Speaker-Listener, but with at most three agents the variations "
            "between the methods are negligible (§4.1)."
        ),
        sources=tuple(Source("paper/mpe", f"{t}-continuous") for t in MPE_TASKS),
        commands=(_cmd("paper/mpe"),),
        plot="curves",
        judge=judge_negligible(
            tuple(Source("paper/mpe", f"{t}-continuous") for t in MPE_TASKS), SEVEN
        ),
        caveats="jaxmarl's MPE against the paper's; 1e6 steps and 2 seeds against 1e7.",
    ),
    Claim(
        key="smax",
        title="SMAX 3m: clip-HAPPO level with the best",
        figure="Fig. 3 (small)",
        paper=(
            "On SMAC clip-HAPPO is best or level with the best of the trust-region methods and "
            "MAPPO (Fig. 3, on three super-hard maps)."
        ),
        sources=(Source("paper/smax", "3m"),),
        commands=(_cmd("paper/smax", "3m"),),
        plot="curves",
        judge=judge_best(
            Source("paper/smax", "3m"),
            ("clip_happo", "happo", "clip_hatrpo", "hatrpo", "mappo"),
            (("clip_happo", "happo"), ("clip_hatrpo", "hatrpo")),
            "clip_happo",
        ),  # fmt: skip
        caveats="SMAX (JAX) against SMAC (StarCraft II); 3m is an easy map, where all should win.",
    ),
    Claim(
        key="theory",
        title="Proposition 1 and Theorem 2",
        figure="Prop. 1, Thm. 2",
        paper=(
            "Proposition 1: with the raw ratio-product weight the variance of the weighted "
            "advantage can grow exponentially with the position; the clipped weight min(R, 1) "
            "prevents it. Theorem 2: Algorithm 1 reaches an ε-Nash equilibrium with ε = O(1/√K)."
        ),
        sources=(
            Source("paper/theory", "prop1"),
            Source("paper/theory", "converge-markov-clipped"),
            Source("paper/theory", "converge-markov-raw"),
            Source("paper/theory", "converge-coordination"),
        ),  # fmt: skip
        commands=("lvmarl experiment paper/theory budget=cpu",),
        plot="theory",
        judge=judge_theory,
    ),
    Claim(
        key="mamujoco",
        title="MaMuJoCo returns: clip-HATRPO above HATRPO, clip-HAPPO best",
        figure="Fig. 2",
        paper="clip-HATRPO beats HATRPO on all nine MaMuJoCo tasks, and clip-HAPPO is best "
        "overall (§4.1).",
        sources=(_HC, Source("paper/mamujoco", "HalfCheetah-6x1")),
        commands=(_cmd("paper/variance", "HalfCheetah-6x1"), _cmd("paper/mamujoco")),
        plot="curves",
        judge=lambda ev: judge_best(
            Source("merged", "HalfCheetah-6x1"),
            ("clip_happo", "happo", "clip_hatrpo", "hatrpo", "mappo"),
            (("clip_hatrpo", "hatrpo"),),
            "clip_happo",
        )(merge(ev, (_HC, Source("paper/mamujoco", "HalfCheetah-6x1")))),  # fmt: skip
        tier=2,
        caveats=GYM + "; one task of nine.",
    ),
    Claim(
        key="smax_large",
        title="SMAX 27m_vs_30m: HAPPO unstable, clip-HAPPO not",
        figure="Fig. 3 (large)",
        paper="On 27m_vs_30m HAPPO's updates are unstable while clip-HAPPO's are not (Fig. 3).",
        sources=(Source("paper/smax", "27m_vs_30m"),),
        commands=(_cmd("paper/smax", "27m_vs_30m"),),
        plot="variance",
        judge=judge_unstable(Source("paper/smax", "27m_vs_30m")),
        tier=2,
        caveats=(
            "SMAX against SMAC; 3e5 steps and 1 seed against 1e7. The 8m_vs_9m runs of Fig. 3 "
            "(clip_happo, happo, mappo; 1e6 steps, 2 seeds; about 2 h more on 2 cores) are not "
            "run: `lvmarl sweep algo=clip_happo,happo,mappo env=smax/8m_vs_9m total_steps=1000000 "
            "seeds=2 out=runs/smax-8m` trains them."
        ),
    ),
    Claim(
        key="fixed_order",
        title="A fixed update order changes little; HAPPO's later agents keep a high variance",
        figure="Fig. 8",
        paper=(
            "Few differences between a fixed and a random order; under a fixed order HAPPO's "
            "later agents suffer a high advantage variance, clip-HAPPO's do not (§4.3)."
        ),
        sources=(_HC, Source("paper/fixed_order", "HalfCheetah-6x1")),
        commands=(_cmd("paper/variance", "HalfCheetah-6x1"), _cmd("paper/fixed_order")),
        plot="curves",
        judge=judge_fixed_order(_HC, Source("paper/fixed_order", "HalfCheetah-6x1")),
        tier=2,
        caveats=GYM + "; HalfCheetah-6x1 instead of the paper's Humanoid-17x1 and Walker2d-6x1.",
    ),
    Claim(
        key="sharing",
        title="One shared actor: clip-HAPPO stable, HAPPO not",
        figure="Fig. 9",
        paper=(
            "With parameters shared and the agents' updates interleaved with the epochs, "
            "clip-HAPPO is the most stable and competitive; HAPPO has the highest variance over "
            "runs (§4.3, on SMAC 8m_vs_9m, MMM2 and 6h_vs_8z)."
        ),
        sources=(Source("paper/sharing", "simple_spread"),),
        commands=(_cmd("paper/sharing"),),
        plot="curves",
        judge=judge_sharing(
            Source("paper/sharing", "simple_spread"), ("clip_happo", "happo", "mappo", "coppo")
        ),
        tier=2,
        caveats="simple_spread instead of the paper's SMAC maps (a CPU budget); 1e6 steps and "
        "2 seeds.",
    ),
)


def merge(evidence: Evidence, sources: tuple[Source, ...]) -> dict[Source, PanelData]:
    """The panels ``sources`` as one panel ``merged/<panel of the first>`` (their runs side by
    side), beside the rest of ``evidence``."""
    merged = dict(evidence)
    tables: dict[str, list] = {"runs": [], "curves": [], "finals": []}
    for source in sources:
        data = evidence.get(source)
        for name, rows in tables.items():
            # run ids are unique within a panel: the panel's folder makes them unique here
            rows += [{**r, "run": f"{source.folder}/{r['run']}"} for r in getattr(data, name, [])]
    if tables["runs"]:
        merged[Source("merged", sources[0].panel)] = PanelData(**tables)
    return merged
