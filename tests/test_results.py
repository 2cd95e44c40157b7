"""``lvmarl results``: the reduced data keep what the page needs (hand-made run folders), the
verdict rules judge as written, the page and figures come from the data, and the committed page
is what its committed data make."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lvmarl import cli
from lvmarl.analysis import claims, results_data, results_page
from lvmarl.analysis.claims import Source

ROOT = Path(__file__).resolve().parents[1]


def _write_run(folder: Path, algo: str, variances: dict[int, list[list[float]]], **keys) -> None:
    """A run folder of ``algo`` whose seed s logs ``variances[s][t]`` (one value per position)
    at iteration t, an evaluation at every other iteration (return 10 s + t) and a finished
    summary."""
    folder.mkdir(parents=True)
    config = {"algo": algo, "env": "mamujoco/HalfCheetah-6x1", "n_envs": 20, "fixed_order": False,
              "share_actor": False, "total_steps": 400, "seeds": 2, **keys}  # fmt: skip
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    positions = len(variances[0][0])
    names = [f"adv_var_pos_{k}" for k in range(positions)]
    names += [f"factor_max_pos_{k}" for k in range(positions)]
    with (folder / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["env_steps", "seed", "iteration", "train_return", "eval_return", *names])
        for t in range(len(variances[0])):
            for seed, rows in variances.items():
                evaluation = 10 * seed + t if t % 2 else ""
                factors = [1 + k for k in range(positions)]
                writer.writerow([100 * (t + 1), seed, t + 1, t, evaluation, *rows[t], *factors])
    summary = {"status": "finished", "env_steps": 100 * len(variances[0]), "seeds": [0, 1],
               "total_wall_seconds": 1800.0, "compile_seconds": 5.0,
               "initial_eval_return": [0.0, 1.0]}  # fmt: skip
    (folder / "summary.json").write_text(json.dumps(summary))


def _panel(folder: Path, runs: dict[str, dict], status: str = "finished") -> None:
    for name, spec in runs.items():
        _write_run(folder / name, **spec)
    index = {"runs": [{"name": n, "status": status} for n in runs]}
    (folder / "sweep.json").write_text(json.dumps(index))


GROWING = {0: [[1, 2, 4], [1, 3, 60], [1, 2, 30], [1, 2, 20]],
           1: [[1, 2, 8], [1, 4, 40], [1, 2, 10], [1, 2, 12]]}  # fmt: skip
FLAT = {0: [[1, 0.9, 0.8], [1, 1.1, 0.9], [1, 0.9, 0.8], [1, 0.9, 0.7]],
        1: [[1, 0.95, 0.9], [1, 1.2, 1.0], [1, 0.9, 0.8], [1, 0.9, 0.9]]}  # fmt: skip


def test_a_panel_reduces_to_every_evaluation_and_the_extremes_of_each_diagnostic(tmp_path):
    _panel(tmp_path / "p", {"algo=happo": {"algo": "happo", "variances": GROWING}})
    data = results_data.reduce_panel(tmp_path / "p")
    (run,) = data.run_ids(algo="happo", n_envs=20)
    # the maximum over training, per seed, and the mean of the last quarter (one of 4 rows)
    assert data.final(run, "max_adv_var_pos_2").tolist() == [60.0, 40.0]
    assert data.final(run, "tail_adv_var_pos_2").tolist() == [20.0, 12.0]
    assert data.final(run, "max_factor_max_pos_2").tolist() == [3.0, 3.0]
    # the last evaluation, at iteration 3 (returns 10 s + t), and the curve from x = 0
    assert data.final(run, "final_eval_return").tolist() == [3.0, 13.0]
    steps, values = data.curve(run, "eval_return")[1]
    assert steps.tolist() == [0.0, 200.0, 400.0] and values.tolist() == [1.0, 11.0, 13.0]
    assert data.by_position(run, "max", "adv_variance") == [
        f"max_adv_var_pos_{k}" for k in range(3)
    ]
    # written and read back, the tables are the same
    results_data.write_panel(tmp_path / "data", data)
    again = results_data.read_panel(tmp_path / "data")
    assert again.final(run, "max_adv_var_pos_2").tolist() == [60.0, 40.0]
    assert again.run_ids(algo="happo", n_envs=20) == [run] and again.digest() == data.digest()


def test_a_long_diagnostic_is_thinned_to_the_grid_with_its_last_point():
    keep = results_data._thin(1000)
    assert len(keep) <= results_data.CURVE_POINTS + 1 and keep[0] == 0 and keep[-1] == 999
    assert results_data._thin(7).tolist() == list(range(7))


def _evidence(tmp_path, happo, clip) -> dict:
    folder = tmp_path / "panel"
    _panel(folder, {"a": {"algo": "happo", "variances": happo},
                    "b": {"algo": "clip_happo", "variances": clip}})  # fmt: skip
    return {Source("paper/variance", "HalfCheetah-6x1"): results_data.reduce_panel(folder)}


@pytest.mark.parametrize(
    ("happo", "clip", "verdict"),
    [
        (GROWING, FLAT, claims.AGREES),
        (FLAT, FLAT, claims.DISAGREES),
        (GROWING, GROWING, claims.DISAGREES),
    ],
)
def test_the_variance_rule_needs_growth_for_happo_and_near_one_for_clip(
    tmp_path, happo, clip, verdict
):
    source = Source("paper/variance", "HalfCheetah-6x1")
    judge = claims.judge_variance((source,), {})
    finding = judge(_evidence(tmp_path, happo, clip))
    assert finding.verdict == verdict
    # a task that is not run leaves the verdict partial at best
    judge = claims.judge_variance((source, Source("paper/variance", "Ant-8x1")), {})
    expected = claims.PARTLY if verdict == claims.AGREES else claims.DISAGREES
    assert judge(_evidence(tmp_path / "again", happo, clip)).verdict == expected
    assert claims.judge_variance((source,), {})({}).verdict == claims.NOT_RUN


def _tree(tmp_path: Path, status: str = "finished") -> Path:
    runs = tmp_path / "runs"
    _panel(runs / "paper" / "variance" / "cpu" / "HalfCheetah-6x1",
           {"algo=happo": {"algo": "happo", "variances": GROWING},
            "algo=clip_happo": {"algo": "clip_happo", "variances": FLAT}}, status)  # fmt: skip
    return runs


def test_results_reduces_finished_panels_and_draws_the_page_from_the_data(tmp_path, capsys):
    runs = _tree(tmp_path)
    out, page = tmp_path / "docs" / "results", tmp_path / "docs" / "results.md"
    code = cli.main(["results", f"runs={runs}", f"out={out}", f"page={page}"])
    assert code == 0
    data = out / "data" / "paper" / "variance" / "HalfCheetah-6x1"
    assert sorted(p.name for p in data.iterdir()) == ["curves.csv", "finals.csv", "runs.csv"]
    text = page.read_text()
    assert "**Verdict: partly.** holds on 1 of 1 task(s) run" in text
    assert "![Figs. 1, 5, 6](results/figures/variance.png)" in text
    assert "| HalfCheetah-6x1 | 2 | 50 [40, 60] |" in text  # IQM of 60 and 40, and its CI
    assert "- Budget: 400 steps per seed, 2 seed(s) per run, n_envs 20; 2 run(s)." in text
    assert "- Wall-clock: 1.0 h of training" in text
    # the figure records the digest of the data it was drawn from
    evidence = results_page.load_evidence(out / "data")
    claim = next(c for c in claims.CLAIMS if c.key == "variance")
    assert results_page.figure_digest(out / "figures" / "variance.png") == results_page._digest(
        claim, evidence
    )
    # from the data alone (the run folders gone), the same page
    import shutil

    shutil.rmtree(runs)
    assert cli.main(["results", f"out={out}", f"page={page}"]) == 0
    assert page.read_text() == text


def test_an_unfinished_panel_is_left_as_it_was(tmp_path, capsys):
    runs = _tree(tmp_path, status="running")
    out = tmp_path / "results"
    assert cli.main(["results", f"runs={runs}", f"out={out}", f"page={tmp_path / 'r.md'}"]) == 0
    assert "not finished, left as it was" in capsys.readouterr().out
    assert not (out / "data" / "paper" / "variance").exists()
    assert "| Figs. 1, 5, 6 | 1 | not run |" in (tmp_path / "r.md").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [(["runs=/no/such/folder"], "is not a folder"), (["colour=red"], "unknown key 'colour'")],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    page = tmp_path / "r.md"
    code = cli.main(["results", *args, f"out={tmp_path / 'o'}", f"page={page}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not page.exists() and not (tmp_path / "o").exists()


def test_the_committed_figures_are_drawn_from_the_committed_data():
    out = ROOT / "docs" / "results"
    evidence = results_page.load_evidence(out / "data")
    drawn = {c.key: c for c in claims.CLAIMS if any(s in evidence for s in c.sources)}
    assert drawn, "docs/results/data holds no panel"
    figures = {p.stem for p in (out / "figures").glob("*.png")}
    assert figures == set(drawn)
    for key, claim in drawn.items():
        path = out / "figures" / f"{key}.png"
        assert results_page.figure_digest(path) == results_page._digest(claim, evidence), key


def test_the_committed_page_is_what_the_committed_data_make(tmp_path):
    out = ROOT / "docs" / "results"
    evidence = results_page.load_evidence(out / "data")
    text, _ = results_page.render(evidence, tmp_path / "results", tmp_path / "results.md")
    assert text == (ROOT / "docs" / "results.md").read_text()


def test_every_claim_reads_panels_of_the_experiment_table():
    from lvmarl.config.experiments import EXPERIMENTS

    for claim in claims.CLAIMS:
        assert claim.commands and claim.paper and claim.figure
        for source in claim.sources:
            spec = EXPERIMENTS[source.experiment]
            if spec.theory:
                assert source.panel in {job.name for job in spec.jobs}
            else:
                assert source.panel in spec.panel_names("cpu"), (claim.key, source)
    assert np.unique([c.key for c in claims.CLAIMS]).size == len(claims.CLAIMS)
