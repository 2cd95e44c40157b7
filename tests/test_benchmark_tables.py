"""docs/performance.md's generated blocks are what ``benchmarks/tables.py`` makes of the
committed JSON in benchmarks/results/, so each number there has one source."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _tables():
    spec = importlib.util.spec_from_file_location("tables", ROOT / "benchmarks" / "tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_performance_doc_tables_come_from_the_committed_json():
    """Every generated block of docs/performance.md is what the script makes of the committed
    JSON, and every block the script makes has its place in the document."""
    tables = _tables()
    text = (ROOT / "docs" / "performance.md").read_text()
    expected = tables.sections()
    held = tables.document_blocks(text)
    assert sorted(held) == sorted(expected)
    for name, body in expected.items():
        assert text.count(tables.start_marker(name)) == 1, name
        assert text.count(tables.end_marker(name)) == 1, name
        assert held[name] == body.strip("\n"), name


def test_write_puts_each_block_between_its_markers(tmp_path):
    """``write`` replaces what lies between a block's markers and nothing else."""
    tables = _tables()
    document = tmp_path / "doc.md"
    start, end = tables.start_marker("a"), tables.end_marker("a")
    document.write_text(f"before\n{start}\nold\n{end}\nafter\n")
    tables.write(document, {"a": "| new |"})
    assert document.read_text() == f"before\n{start}\n| new |\n{end}\nafter\n"
    assert tables.document_blocks(document.read_text()) == {"a": "| new |"}


def test_tables_give_each_variant_its_ratio_to_the_peer():
    """Hand-made JSON: the peer table's ratios are the medians' ratios."""
    tables = _tables()
    meta = {"command": "c", "machine": "m", "date": "d"}

    def medians(rate, compile_seconds):
        return {
            "runs": 1,
            "env_steps_per_second": rate,
            "compile_seconds": compile_seconds,
            "rate_vs_peer": rate / 1000,
            "compile_vs_peer": compile_seconds / 10,
        }

    before = {**meta, "medians": {"mappo": medians(500, 20)}}
    after = {**meta, "medians": {"mappo": medians(1500, 5)}}
    row = tables.peer_table(before, after, ("a", "b")).splitlines()[2]
    assert row == "| mappo | 500 | 0.50 | 1,500 | 1.50 | 20.0 | 2.00 | 5.0 | 0.50 |"


def test_drift_table_gives_each_variants_spread():
    """Hand-made runs: the slowest, the fastest and their ratio per variant; failed runs are
    left out."""
    tables = _tables()
    peer = {
        "command": "c",
        "machine": "m",
        "date": "d",
        "runs": [
            {"variant": "a", "env_steps_per_second": 100.0},
            {"variant": "a", "env_steps_per_second": 150.0},
            {"variant": "a", "error": "boom"},
            {"variant": "b", "env_steps_per_second": 80.0},
        ],
    }
    lines = tables.drift_table(peer, "peer.json").splitlines()
    assert lines[2] == "| a | 2 | 100 | 150 | 1.50 |"
    assert lines[3] == "| b | 1 | 80 | 80 | 1.00 |"


def test_scaling_table_shows_the_bound_only_without_a_gru():
    tables = _tables()
    row = {
        "task": "spread:3",
        "setting": "mpe_paper",
        "recurrent": False,
        "agents": 3,
        "obs_dim": 18,
        "rollout_s": 0.03512,
        "values_gae_s": 0.006,
        "actors_s": 0.092,
        "critic_s": 0.027,
        "actor_per_agent_s": 0.0307,
        "roofline_actor_per_agent_s": 0.023,
        "compile_seconds": 9.94,
        "second_start_seconds": 0.921,
    }
    recurrent = dict(row, task="smax/8m", setting="preset", recurrent=True)
    del recurrent["second_start_seconds"]
    data = {
        "command": "c",
        "machine": "m",
        "date": "d",
        "results": [row, recurrent],
        "summary": {"actor_ms_per_agent_slope": 30.5},
    }
    lines = tables.scaling_table([("scaling.json", data)]).splitlines()
    assert lines[2] == (
        "| spread:3 | MPE setting | 3 | 18 | 0.035 | 0.006 | 0.092 | 0.027 | 0.031 (0.023) "
        "| 9.9 | 0.92 |"
    )
    assert lines[3] == (
        "| smax/8m | preset, GRU | 3 | 18 | 0.035 | 0.006 | 0.092 | 0.027 | 0.031 | 9.9 | – |"
    )
    assert lines[-1].endswith("fitted slope: 30.5 ms.")
