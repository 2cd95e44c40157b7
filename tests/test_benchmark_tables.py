"""docs/performance.md's generated section is what ``benchmarks/tables.py`` makes of the
committed JSON in benchmarks/results/, so each number there has one source."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).parents[1]
START, END = "<!-- tables: python benchmarks/tables.py -->", "<!-- end of tables -->"


def _tables():
    spec = importlib.util.spec_from_file_location("tables", ROOT / "benchmarks" / "tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_performance_doc_tables_come_from_the_committed_json():
    text = (ROOT / "docs" / "performance.md").read_text()
    assert text.count(START) == 1 and text.count(END) == 1
    generated = text.split(START, 1)[1].split(END, 1)[0].strip("\n")
    assert generated == _tables().section().strip("\n")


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
