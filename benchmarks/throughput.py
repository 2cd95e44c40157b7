"""Training throughput and peak memory, printed as JSON.

For each algorithm: env steps/s of training (compile excluded, reported apart) and the peak
resident memory of a fresh process, at
- ``paper``: the paper's MPE setting (20 envs x 200 steps, MLP 128x128, 5 epochs, 1 minibatch),
  one seed;
- ``paper_8_seeds``: the same with 8 seeds vmapped in one process (total env steps/s);
- ``throughput``: 8 seeds x 64 envs x 100 steps, the setting we recommend for sweeps on a CPU.

Each measurement runs in its own subprocess so that peak RSS is its own; the rate is the median
of ``--repeats`` timed chunks of ``--iterations`` iterations (the best chunk is reported too: on a
shared machine the two can differ by a third). ``--end-to-end N`` also runs ``lvmarl train`` for
N iterations per algorithm and setting, and reports env steps over the process's wall clock less
its compile time, so that imports, evaluation, logging and checkpoints count.

    python benchmarks/throughput.py [--algos happo,clip_happo] [--settings paper] [--iterations 10]
        [--repeats 5] [--end-to-end 100]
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
from pathlib import Path

SETTINGS = {
    "paper": {"seeds": 1, "n_envs": 20, "rollout_len": 200},
    "paper_8_seeds": {"seeds": 8, "n_envs": 20, "rollout_len": 200},
    "throughput": {"seeds": 8, "n_envs": 64, "rollout_len": 100},
}
ALGOS = ("clip_happo", "happo", "mappo", "ippo", "clip_hatrpo", "hatrpo")


def measure(algo: str, setting: str, iterations: int, env: str, repeats: int) -> dict:
    """Run in this process: compile, then time ``repeats`` chunks of ``iterations`` iterations
    for every seed (the median chunk gives the rate; the best one is reported too)."""
    import jax

    from lvmarl.config import build
    from lvmarl.envs import make
    from lvmarl.training.config import TrainConfig
    from lvmarl.training.learner import Learner

    values = dict(SETTINGS[setting], algo=algo, env=env, hidden="128,128", ppo_epochs=5)
    values["total_steps"] = values["n_envs"] * values["rollout_len"] * iterations
    config = build(TrainConfig, values)
    task = make(config.env, action_space=config.action_space, episode_length=config.episode_length)
    learner = Learner(config, task)
    keys = jax.numpy.stack([jax.random.PRNGKey(i) for i in range(config.seeds)])
    start = time.perf_counter()
    states = learner.init_seeds(keys)
    rollouts = learner.init_rollout_seeds(keys)
    run = learner.compile_chunk(states, rollouts, iterations)
    compile_seconds = time.perf_counter() - start
    # One untimed pass so that first-call allocation is not counted.
    states, rollouts, metrics = run(states, rollouts)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        states, rollouts, metrics = run(states, rollouts)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    steps = iterations * config.batch_size * config.seeds
    return {
        "algo": algo,
        "setting": setting,
        "env": env,
        "seeds": config.seeds,
        "n_envs": config.n_envs,
        "rollout_len": config.rollout_len,
        "iterations_timed": iterations,
        "repeats": repeats,
        "env_steps_per_second": round(steps / seconds, 1),
        "best_env_steps_per_second": round(steps / min(times), 1),
        "seconds_per_iteration": round(seconds / iterations, 4),
        "compile_seconds": round(compile_seconds, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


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
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        algo, setting = args.one.split(":")
        print(json.dumps(measure(algo, setting, args.iterations, args.env, args.repeats)))
        return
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
    import jax

    print(
        json.dumps(
            {
                "machine": {
                    "cpus": os.cpu_count(),
                    "platform": platform.platform(),
                    "backend": jax.default_backend(),
                    "jax": jax.__version__,
                },
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
