"""Training throughput and peak memory, printed as JSON.

For each algorithm: env steps/s of training (compile excluded, reported apart) and the peak
resident memory of a fresh process, at
- ``paper``: the paper's MPE setting (20 envs x 200 steps, MLP 128x128, 5 epochs, 1 minibatch),
  one seed;
- ``paper_overlapped`` and ``paper_one_program``: the same with ``overlap=true`` (the actors
  and the critics trained at once on two threads) and ``overlap=false`` (each chunk of
  iterations one compiled program, the default at this setting);
- ``paper_8_seeds``: the same with 8 seeds in one process (total env steps/s);
- ``throughput``: 8 seeds x 64 envs x 100 steps, the setting we recommend for sweeps on a CPU.

Each measurement runs in its own subprocess so that peak RSS is its own; the rate is the median
of ``--repeats`` timed chunks of ``--iterations`` iterations (the best chunk is reported too: on a
shared machine the two can differ by a third). ``--end-to-end N`` also runs ``lvmarl train`` for
N iterations per algorithm and setting, and reports env steps over the process's wall clock less
its compile time, so that imports, evaluation, logging and checkpoints count.

``--side-by-side`` instead compiles everything in one process and times the chunks in turns
(a chunk of each, ``--repeats`` times): on a machine whose speed drifts from minute to minute,
the way to compare two algorithms or settings (no peak memory per measurement then).

    python benchmarks/throughput.py [--algos happo,clip_happo] [--settings paper] [--iterations 10]
        [--repeats 5] [--end-to-end 100] [--side-by-side]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

SETTINGS = {
    "paper": {"seeds": 1, "n_envs": 20, "rollout_len": 200},
    "paper_overlapped": {"seeds": 1, "n_envs": 20, "rollout_len": 200, "overlap": "true"},
    "paper_one_program": {"seeds": 1, "n_envs": 20, "rollout_len": 200, "overlap": "false"},
    "paper_8_seeds": {"seeds": 8, "n_envs": 20, "rollout_len": 200},
    "throughput": {"seeds": 8, "n_envs": 64, "rollout_len": 100},
}
ALGOS = ("clip_happo", "happo", "mappo", "ippo", "clip_hatrpo", "hatrpo")


class Prepared(NamedTuple):
    """A training backend compiled for chunks of ``iterations`` iterations, ready to be
    timed."""

    info: dict
    steps: int  # env steps of one chunk, all seeds
    run: Callable[[], Any]  # runs one chunk and waits for it


def prepare(algo: str, setting: str, iterations: int, env: str) -> Prepared:
    """Build ``algo``'s training backend at ``setting`` as ``lvmarl train`` does (its programs
    and its evaluation compiled; compile_seconds) and run one chunk untimed (first-call
    allocation)."""
    import jax

    from lvmarl.config.engine import build
    from lvmarl.config.train import TrainConfig
    from lvmarl.envs import make
    from lvmarl.training.backends import JaxBackend
    from lvmarl.training.learner import Learner

    values = dict(SETTINGS[setting], algo=algo, env=env, hidden="128,128", ppo_epochs=5)
    values["total_steps"] = values["n_envs"] * values["rollout_len"] * iterations
    config = build(TrainConfig, values)
    task = make(config.env, action_space=config.action_space, episode_length=config.episode_length)
    learner = Learner(config, task)
    keys = jax.numpy.stack([jax.random.PRNGKey(i) for i in range(config.seeds)])
    start = time.perf_counter()
    backend = JaxBackend(learner, keys, [iterations], jax.random.PRNGKey(0))
    compile_seconds = time.perf_counter() - start

    def run():
        backend.run(iterations)  # its metrics come back to the host: the chunk has ended

    run()
    info = {
        "algo": algo,
        "setting": setting,
        "env": env,
        "seeds": config.seeds,
        "overlap": config.overlap,
        "n_envs": config.n_envs,
        "rollout_len": config.rollout_len,
        "iterations_timed": iterations,
        "compile_seconds": round(compile_seconds, 2),
    }
    return Prepared(info, iterations * config.batch_size * config.seeds, run)


def _timed(run: Callable[[], Any]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def _rates(prepared: Prepared, times: list[float]) -> dict:
    """The median chunk gives the rate; the best one is reported too."""
    seconds = statistics.median(times)
    return {
        **prepared.info,
        "repeats": len(times),
        "env_steps_per_second": round(prepared.steps / seconds, 1),
        "best_env_steps_per_second": round(prepared.steps / min(times), 1),
        "seconds_per_iteration": round(seconds / prepared.info["iterations_timed"], 4),
    }


def measure(algo: str, setting: str, iterations: int, env: str, repeats: int) -> dict:
    """Run in this process: compile, then time ``repeats`` chunks of ``iterations`` iterations
    for every seed, and the process's peak memory."""
    prepared = prepare(algo, setting, iterations, env)
    times = [_timed(prepared.run) for _ in range(repeats)]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {**_rates(prepared, times), "peak_rss_mb": round(peak, 1)}


def side_by_side(entries: list[tuple[str, str]], iterations: int, env: str, repeats: int):
    """Every (algo, setting) compiled in this one process, then ``repeats`` rounds that time
    one chunk of each in turn: on a machine whose speed drifts, the only fair comparison.
    No peak memory per entry (they share the process)."""
    prepared = [prepare(algo, setting, iterations, env) for algo, setting in entries]
    times: list[list[float]] = [[] for _ in prepared]
    for _ in range(repeats):
        for entry, entry_times in zip(prepared, times, strict=True):
            entry_times.append(_timed(entry.run))
    return [{**_rates(p, t), "side_by_side": True} for p, t in zip(prepared, times, strict=True)]


def end_to_end(algo: str, setting: str, iterations: int, env: str) -> dict:
    """``lvmarl train`` in a fresh process for ``iterations`` iterations with the run's own
    evaluation, logging and checkpoints: env steps over the process's wall clock less its
    compile time (imports count), and over the training loop's own wall clock."""
    values = dict(SETTINGS[setting], algo=algo, env=env, hidden="128,128", ppo_epochs=5)
    steps = values["n_envs"] * values["rollout_len"] * iterations * values["seeds"]
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        keys = {k: v for k, v in values.items() if k != "seeds"}
        arguments = [f"{k}={v}" for k, v in keys.items()]
        arguments += [f"seeds={values['seeds']}", f"total_steps={steps // values['seeds']}"]
        arguments += [f"out={out}", "progress=false", "compile_cache=off"]
        command = [sys.executable, "-m", "lvmarl.cli", "train", *arguments]
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        process_seconds = time.perf_counter() - start
        if done.returncode:
            return {"algo": algo, "setting": setting, "error": done.stderr[-500:]}
        summary = json.loads((out / "summary.json").read_text())
    compile_seconds = summary["compile_seconds"]
    return {
        "algo": algo,
        "setting": f"{setting}_end_to_end",
        "env": env,
        "seeds": values["seeds"],
        "iterations": iterations,
        "env_steps_per_second": round(steps / (process_seconds - compile_seconds), 1),
        "loop_env_steps_per_second": round(steps / summary["wall_seconds"], 1),
        "process_seconds": round(process_seconds, 2),
        "compile_seconds": compile_seconds,
    }


def in_subprocesses(args: argparse.Namespace) -> list[dict]:
    """Each measurement in a fresh process of its own (so that its peak memory is its own),
    and ``lvmarl train`` end to end after it when asked."""
    results = []
    for setting in args.settings.split(","):
        for algo in args.algos.split(","):
            command = [sys.executable, __file__, "--one", f"{algo}:{setting}"]
            command += ["--iterations", str(args.iterations), "--repeats", str(args.repeats)]
            command += ["--env", args.env]
            done = subprocess.run(command, capture_output=True, text=True, check=False)
            lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
            if done.returncode or not lines:
                results.append({"algo": algo, "setting": setting, "error": done.stderr[-500:]})
            else:
                results.append(json.loads(lines[-1]))
            print(json.dumps(results[-1]), file=sys.stderr)
            if args.end_to_end:
                results.append(end_to_end(algo, setting, args.end_to_end, args.env))
                print(json.dumps(results[-1]), file=sys.stderr)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5, help="timed chunks (median reported)")
    parser.add_argument(
        "--end-to-end",
        type=int,
        default=0,
        metavar="ITERATIONS",
        help="also time `lvmarl train` processes of this many iterations (0: skip)",
    )
    parser.add_argument("--env", default="mpe/simple_spread")
    parser.add_argument(
        "--side-by-side",
        action="store_true",
        help="compile every algorithm and setting in this one process and time their chunks "
        "in turns (no peak memory per measurement)",
    )
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.side_by_side and args.end_to_end:
        parser.error("--end-to-end times processes of their own; leave out --side-by-side")
    if args.one:
        algo, setting = args.one.split(":")
        print(json.dumps(measure(algo, setting, args.iterations, args.env, args.repeats)))
        return
    if args.side_by_side:
        entries = [(a, s) for s in args.settings.split(",") for a in args.algos.split(",")]
        results = side_by_side(entries, args.iterations, args.env, args.repeats)
    else:
        results = in_subprocesses(args)
    import jax

    sys.path.insert(0, str(Path(__file__).parent))
    from provenance import header, publish

    result = {
        **header("throughput"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "backend": jax.default_backend(),
            "jax": jax.__version__,
        },
        "results": results,
    }
    publish(result, args.out, indent=2)


if __name__ == "__main__":
    main()
