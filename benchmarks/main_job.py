"""The main job, ``lvmarl train`` with no arguments (or with ``--keys``), run as a user runs
it, printed as JSON.

Each run is a fresh process with ``compile_cache=off``, so it pays its first compile. For each
run: the process's wall clock, the compile time, the training loop's env steps per second
(``summary.json``'s ``sps``: evaluations and checkpoints included), the process's rate (env
steps over the wall clock less the compile time, so that imports count), the peak resident
memory, and the first and last evaluation returns. At the end: whether every run's
``metrics.csv`` was byte-identical (a run is a function of its configuration).

    python benchmarks/main_job.py [--runs 2] [--keys algo=happo total_steps=400000] [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_run(keys: list[str], folder: Path) -> dict:
    """``lvmarl train`` in a fresh process, writing into ``folder``."""
    command = [sys.executable, "-m", "lvmarl.cli", "train", *keys]
    command += ["compile_cache=off", "progress=false", f"out={folder}"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode:
        return {"error": done.stderr.strip().splitlines()[-3:]}
    summary = json.loads((folder / "summary.json").read_text())
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    steps = summary["env_steps"] * len(summary["seeds"])
    return {
        "process_seconds": round(wall, 1),
        "compile_seconds": summary["compile_seconds"],
        "loop_env_steps_per_second": summary["sps"],
        "process_env_steps_per_second": round(steps / (wall - summary["compile_seconds"]), 1),
        "env_steps": steps,
        # the largest child so far: each run is at least as large as the one before it
        "peak_rss_mb_so_far": round(children.ru_maxrss / 1024, 1),
        "initial_eval_return": summary["initial_eval_return"],
        "final_eval_return": summary["final_eval_return"],
        "metrics_sha256": hashlib.sha256((folder / "metrics.csv").read_bytes()).hexdigest(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--keys", nargs="*", default=[], help="key=value for lvmarl train")
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    args = parser.parse_args()
    runs = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="lvmarl-main-job-") as folder:
            runs.append(one_run(args.keys, Path(folder) / "run"))
        print(json.dumps(runs[-1]), file=sys.stderr)
    digests = {r.get("metrics_sha256") for r in runs}
    sys.path.insert(0, str(Path(__file__).parent))
    from provenance import header, publish

    result = {
        **header("main_job"),
        "platform": platform.platform(),
        "keys": args.keys,
        "runs": runs,
        "metrics_identical": len(digests) == 1 and None not in digests,
    }
    publish(result, args.out, indent=2)


if __name__ == "__main__":
    main()
