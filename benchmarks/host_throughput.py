"""Host-path throughput (MuJoCo, PettingZoo), printed as JSON.

For each worker layout (``--workers 0,2``: environments in this process, or in that many worker
processes):
- ``random_steps_per_second``: the environments' own stepping rate, ``n_envs`` environments
  with random actions through the same ``HostVector`` (the bound the simulator sets);
- ``train_steps_per_second``: training at the task's preset (20 envs × 200 steps by default),
  compile excluded, with the per-iteration split into environment stepping, policy calls and
  the compiled update; ``fraction_of_random``: the ratio of the two.

Peak resident memory of the process is reported after training.

    python benchmarks/host_throughput.py --env mamujoco/Humanoid-17x1 --iterations 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path


def random_rate(task, n_envs: int, steps: int, workers: int) -> float:
    import numpy as np

    from lvmarl.rollout.host_vector import HostVector

    rng = np.random.default_rng(0)
    mask = task.agent_action_mask
    with HostVector([task.make_env] * n_envs, workers) as vector:
        vector.reset(list(range(n_envs)))
        actions = rng.uniform(-1, 1, (steps, n_envs) + mask.shape).astype(np.float32) * mask
        start = time.perf_counter()
        for t in range(steps):
            vector.step(actions[t])
        return n_envs * steps / (time.perf_counter() - start)


def measure(env: str, algo: str, iterations: int, workers: int, overrides: dict) -> dict:
    import jax

    from lvmarl.config.engine import build
    from lvmarl.config.train import TrainConfig, make_task, preset_for
    from lvmarl.training.backends import HostBackend
    from lvmarl.training.learner import Learner

    values = dict(preset_for(algo, env), algo=algo, env=env, env_workers=workers, **overrides)
    values["total_steps"] = values.get("n_envs", 20) * values.get("rollout_len", 200)
    config = build(TrainConfig, values)
    task = make_task(config)
    random = random_rate(task, config.n_envs, config.rollout_len, workers)

    learner = Learner(config, task)
    keys = jax.numpy.stack([jax.random.PRNGKey(0)])
    start = time.perf_counter()
    backend = HostBackend(learner, task, [0], keys)
    compile_seconds = time.perf_counter() - start
    try:
        backend.run(1)  # untimed: first-call allocations
        for name in backend.seconds:
            backend.seconds[name] = 0.0
        backend.rollout.seconds = {k: 0.0 for k in backend.rollout.seconds}
        start = time.perf_counter()
        backend.run(iterations)
        seconds = time.perf_counter() - start
    finally:
        backend.close()
    steps = iterations * config.batch_size
    split = {k: round(v / iterations, 4) for k, v in backend.seconds.items()}
    split["other"] = round(seconds / iterations - sum(split.values()), 4)
    train_rate = steps / seconds
    return {
        "env": env,
        "algo": algo,
        "workers": workers,
        "n_envs": config.n_envs,
        "rollout_len": config.rollout_len,
        "agents": task.num_agents,
        "ppo_epochs": config.ppo_epochs,
        "hidden": list(config.hidden),
        "random_steps_per_second": round(random, 1),
        "train_steps_per_second": round(train_rate, 1),
        "fraction_of_random": round(train_rate / random, 3),
        "seconds_per_iteration": split,
        "compile_seconds": round(compile_seconds, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3")
    parser.add_argument("--algo", default="clip_happo")
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--set", nargs="*", default=[], help="extra key=value overrides")
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    if args.one is not None:
        print(json.dumps(measure(args.env, args.algo, args.iterations, args.one, overrides)))
        return
    results = []
    for workers in [int(w) for w in args.workers.split(",")]:
        command = [sys.executable, __file__, "--env", args.env, "--algo", args.algo]
        command += ["--iterations", str(args.iterations), "--one", str(workers)]
        if args.set:
            command += ["--set", *args.set]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
        if done.returncode or not lines:
            results.append({"workers": workers, "error": done.stderr[-800:]})
        else:
            results.append(json.loads(lines[-1]))
        print(json.dumps(results[-1]), file=sys.stderr)
    sys.path.insert(0, str(Path(__file__).parent))
    from provenance import header, publish

    result = {
        **header("host_throughput"),
        "platform": platform.platform(),
        "load_average": os.getloadavg(),
        "env": args.env,
        "algo": args.algo,
        "results": results,
    }
    publish(result, args.out, indent=2)


if __name__ == "__main__":
    main()
