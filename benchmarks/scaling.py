"""Cost per training iteration as the number of agents grows, printed as JSON.

For each task (a fresh subprocess each, so that compile time and peak memory are its own):

- ``compile_seconds``: ahead-of-time compilation of one whole training iteration (rollout,
  values and GAE, every actor update, the critics), as ``lvmarl train`` compiles it;
- the per-iteration split, each part compiled on its own and timed over ``--repeats`` calls
  (median): ``rollout`` (T steps of E environments under the current policies), ``values_gae``,
  ``actors`` (every agent's update by the algorithm's scheme: the whole update less the other
  two parts) and ``critic``;
- ``roofline_actor_per_agent``: the bare matrix multiplications of one agent's PPO update at
  the same shapes (per epoch, the MLP's forward and backward products on every sample, plus one
  forward pass for the next agent's factor); ``actor_per_agent`` is the measured actor time
  divided by N, and their ratio is the fraction of the bound reached. The bound is approximate:
  it counts the factor's forward pass in every epoch (the update makes it once, so the ratio can
  exceed 1) and leaves out GRUs (no bound for recurrent networks).

``--preset``: each task's own preset for ``--algo`` (the paper's SMAC settings for ``smax/...``:
network, recurrence, epochs, minibatches and rollout size) instead of the MPE paper setting;
``--n-envs`` and ``--rollout-len`` are then ignored.

- ``second_start_seconds``: in a further fresh process, what ``lvmarl train``'s second run of
  the same configuration reports as ``compiled in`` (initialization, the environments' reset
  and the chunk program, loaded from the program store and the persistent compilation cache
  that the first process filled, in a temporary folder), without the evaluation program.

Host tasks (``mamujoco/...``, stepped from Python) are measured the same way, except that
``rollout`` is the host loop (the simulator's steps and the compiled policy calls, as
``lvmarl train`` runs them with ``env_workers=0``), and ``compile_seconds`` and
``second_start_seconds`` cover what such a run compiles: the policy call and the update
program (creating the environments is left out); ``rollout_env_step_s`` and
``rollout_policy_s`` split the host loop into the simulator's steps and the policy calls.

At the end, the least-squares slope of the actor time in N (ms per agent) and the ranges of the
compile time and of the second start over the tasks.

Tasks: ``spread:N`` (jaxmarl's simple_spread with N agents and N landmarks, continuous
actions), ``majority:N`` (the 2N-agent majority game of Proposition 1, ``majority/N``), or any
registered task name (e.g. ``smax/3s5z_vs_3s6z``, ``smax/27m_vs_30m``,
``mamujoco/Humanoid-17x1``).

    python benchmarks/scaling.py [--tasks spread:3,spread:6,spread:12,spread:24]
        [--algo clip_happo] [--repeats 5] [--n-envs 20] [--rollout-len 200]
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

DEFAULT_TASKS = "spread:3,spread:6,spread:12,spread:24"


def _task(name: str, config):
    from lvmarl.envs import make

    if name.startswith("spread:"):
        from lvmarl.envs.mpe import make_mpe

        return make_mpe("simple_spread", num_agents=int(name.split(":")[1]))
    if name.startswith("majority:"):
        return make(f"majority/{name.split(':')[1]}")
    return make(name, episode_length=config.episode_length)


def _timed(fn, *args, repeats: int) -> float:
    """Median seconds of ``fn(*args)`` after one warm-up call."""
    import jax

    jax.block_until_ready(fn(*args))
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds)


def _roofline(samples: int, sizes: list[int], epochs: int, repeats: int) -> float:
    """Seconds of the bare products of one agent's PPO update: per epoch, a forward pass
    (one product per layer), the backward pass (weight gradients for every layer, input
    gradients for all but the first) and one more forward pass (the factor)."""
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.PRNGKey(0), len(sizes))
    weights = [
        jax.random.normal(k, (a, b), jnp.float32) * 0.05
        for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=False)
    ]
    x = jax.random.normal(keys[-1], (samples, sizes[0]), jnp.float32)

    def products(weights, x):
        def epoch(carry, _):
            ws, total = carry
            acts = [x]
            for w in ws:
                acts.append(acts[-1] @ w)
            grad = acts[-1]
            new = []
            for i in reversed(range(len(ws))):
                new.append(ws[i] - 1e-6 * (acts[i].T @ grad))
                if i:
                    grad = grad @ ws[i].T
            ws = new[::-1]
            h = x
            for w in ws:
                h = h @ w
            return (ws, total + h.sum()), None

        (_, total), _ = jax.lax.scan(epoch, (weights, jnp.float32(0)), None, length=epochs)
        return total

    return _timed(jax.jit(products), weights, x, repeats=repeats)


def _learner(name: str, algo: str, n_envs: int, rollout_len: int, preset: bool, store: str):
    """The task's learner for one iteration, its programs kept in ``store`` (a folder for the
    persistent compilation cache and the program store)."""
    from lvmarl.config.train import make_config
    from lvmarl.runs import compile_cache
    from lvmarl.runs.program_store import FOLDER_NAME, ProgramStore
    from lvmarl.training.learner import Learner

    env = name if "/" in name else "mpe/simple_spread"
    if preset:
        # the preset's rollout size first, then a configuration of one iteration of it
        size = make_config(algo=algo, env=env, progress=False)
        config = make_config(
            algo=algo, env=env, total_steps=size.n_envs * size.rollout_len, progress=False
        )
    else:
        config = make_config(
            algo=algo,
            env=env,
            n_envs=n_envs,
            rollout_len=rollout_len,
            hidden=(128, 128),
            ppo_epochs=5,
            num_minibatches=1,
            critic_epochs=5,
            total_steps=n_envs * rollout_len,
            progress=False,
        )
    task = _task(name, config)
    learner = Learner(config, task)
    if store:
        folder = compile_cache.configure(store)
        learner.programs = ProgramStore(Path(folder) / FOLDER_NAME, f"{name} {config!r}")
    return config, task, learner


def _host_rollout(task, learner, keys):
    """One seed's host environments (created, not timed: building MuJoCo models is no compile)."""
    from lvmarl.rollout.host_rollout import HostRollout

    return HostRollout(task, learner, [0], keys, workers=0)


def _compile_host(learner, host, states) -> None:
    """What a host task compiles: the policy call and the update program."""
    host.warm_up(states.actor_params)
    learner.compile_update(states, host.trajectory_shapes())


def second_start(
    name: str, algo: str, n_envs: int, rollout_len: int, preset: bool, store: str
) -> dict:
    """In this process, after ``measure`` filled ``store``: the time to the compiled programs
    (the chunk; for a host task, the policy call and the update)."""
    import jax

    from lvmarl.envs.host import is_host

    _, task, learner = _learner(name, algo, n_envs, rollout_len, preset, store)
    keys = jax.random.PRNGKey(0)[None]
    if is_host(task):
        host = _host_rollout(task, learner, keys)
        start = time.perf_counter()
        _compile_host(learner, host, learner.init_seeds(keys))
        host.close()
        seconds = time.perf_counter() - start
        return {"second_start_seconds": round(seconds, 2), "loaded": learner.programs.loaded}
    start = time.perf_counter()  # where lvmarl train's "compiled in" starts
    from lvmarl.training.program import TrainingProgram

    states = learner.init_seeds(keys)
    program = TrainingProgram(learner)
    rollouts = program.acting.init_rollout_seeds(keys)
    program.compile_chunk(states, rollouts, 1)
    return {
        "second_start_seconds": round(time.perf_counter() - start, 2),
        "loaded": learner.programs.loaded,
    }


def measure(
    name: str,
    algo: str,
    repeats: int,
    n_envs: int,
    rollout_len: int,
    preset: bool = False,
    store: str = "",
) -> dict:
    """In this process: compile one iteration, then time its parts. ``preset``: the task's own
    preset for ``algo`` (network, epochs, minibatches, recurrence, rollout size) instead of the
    MPE paper setting."""
    import jax

    from lvmarl.envs.host import is_host
    from lvmarl.training.program import TrainingProgram

    config, task, learner = _learner(name, algo, n_envs, rollout_len, preset, store)
    n_envs, rollout_len = config.n_envs, config.rollout_len
    key = jax.random.PRNGKey(0)
    keys = key[None]
    states = learner.init_seeds(keys)
    state = learner.init(key)
    if is_host(task):
        # stepped from Python: the rollout is the host loop (simulator and policy calls), and
        # the compiled program is the update
        host = _host_rollout(task, learner, keys)
        start = time.perf_counter()
        _compile_host(learner, host, states)
        compile_seconds = time.perf_counter() - start
        trajectory = jax.tree.map(
            lambda x: jax.numpy.asarray(x[0]), host.collect(states.actor_params)
        )
        t_rollout = _timed(host.collect, states.actor_params, repeats=repeats)
        collects = repeats + 2  # the trajectory's, the warm-up's and the timed ones
        host_split = {f"rollout_{k}_s": round(v / collects, 4) for k, v in host.seconds.items()}
        host.close()
    else:
        host_split = {}
        program = TrainingProgram(learner)
        rollouts = program.acting.init_rollout_seeds(keys)
        start = time.perf_counter()
        program.compile_chunk(states, rollouts, 1)
        compile_seconds = time.perf_counter() - start
        rollout_state = jax.jit(program.acting.init_rollout)(key)
        rollout = jax.jit(program.acting.rollout)
        _, trajectory = rollout(state, rollout_state)
        t_rollout = _timed(rollout, state, rollout_state, repeats=repeats)
    update = jax.jit(learner.update)
    advantages = jax.jit(learner.advantages)

    def critic_only(state, trajectory):
        critic_outputs, _, _, returns = learner.advantages(state, trajectory)
        batch = learner.critic_batch(trajectory, critic_outputs, returns)
        _, critic_lr = learner._learning_rates(state.iteration)
        return learner.train_critics(state, batch, jax.random.PRNGKey(1), critic_lr)

    critic = jax.jit(critic_only)
    t_values = _timed(advantages, state, trajectory, repeats=repeats)
    t_update = _timed(update, state, trajectory, repeats=repeats)
    # critic_only recomputes the values; its own cost is the difference
    t_critic = max(_timed(critic, state, trajectory, repeats=repeats) - t_values, 0.0)
    t_actors = max(t_update - t_values - t_critic, 0.0)
    n = task.num_agents
    samples = n_envs * rollout_len
    sizes = [task.obs_dim, *config.hidden, task.action_dim]
    roofline = _roofline(samples, sizes, config.ppo_epochs, repeats)
    return {
        "task": name,
        "algo": algo,
        "setting": "preset" if preset else "mpe_paper",
        "hidden": list(config.hidden),
        "recurrent": config.recurrent,
        "ppo_epochs": config.ppo_epochs,
        "num_minibatches": config.num_minibatches,
        "agents": n,
        "obs_dim": task.obs_dim,
        "action_dim": task.action_dim,
        "samples_per_iteration": samples,
        "compile_seconds": round(compile_seconds, 2),
        "rollout_s": round(t_rollout, 4),
        **host_split,
        "values_gae_s": round(t_values, 4),
        "actors_s": round(t_actors, 4),
        "critic_s": round(t_critic, 4),
        "iteration_s": round(t_rollout + t_update, 4),
        "actor_per_agent_s": round(t_actors / n, 4),
        "roofline_actor_per_agent_s": round(roofline, 4),
        "fraction_of_roofline": round(roofline / (t_actors / n), 3) if t_actors else None,
        "env_steps_per_second": round(samples / (t_rollout + t_update), 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _slope(xs: list[float], ys: list[float]) -> float | None:
    if len(xs) < 2:
        return None
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / den if den else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=DEFAULT_TASKS)
    parser.add_argument("--algo", default="clip_happo")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--n-envs", type=int, default=20)
    parser.add_argument("--rollout-len", type=int, default=200)
    parser.add_argument(
        "--preset",
        action="store_true",
        help="each task's own preset for --algo (the paper's SMAC settings for smax/...); "
        "ignores --n-envs and --rollout-len",
    )
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--second", help=argparse.SUPPRESS)
    parser.add_argument("--store", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    sizes = (args.n_envs, args.rollout_len, args.preset, args.store)
    if args.one:
        print(json.dumps(measure(args.one, args.algo, args.repeats, *sizes)))
        return
    if args.second:
        print(json.dumps(second_start(args.second, args.algo, *sizes)))
        return
    results = []
    for name in args.tasks.split(","):
        with tempfile.TemporaryDirectory(prefix="lvmarl-scaling-") as store:
            command = [sys.executable, __file__, "--algo", args.algo, "--store", store]
            command += ["--repeats", str(args.repeats), "--n-envs", str(args.n_envs)]
            command += ["--rollout-len", str(args.rollout_len)]
            command += ["--preset"] if args.preset else []
            result: dict = {"task": name}
            for role in ("--one", "--second"):
                done = subprocess.run(
                    command + [role, name], capture_output=True, text=True, env=os.environ.copy()
                )
                if done.returncode:
                    result = {"task": name, "error": done.stderr.strip().splitlines()[-1:]}
                    break
                result.update(json.loads(done.stdout.strip().splitlines()[-1]))
        results.append(result)
    ok = [r for r in results if "error" not in r]
    agents = [r["agents"] for r in ok]
    summary = {
        "actor_ms_per_agent_slope": (
            round(1e3 * s, 2)
            if (s := _slope(agents, [r["actors_s"] for r in ok])) is not None
            else None
        ),
        "compile_seconds_range": (
            [min(r["compile_seconds"] for r in ok), max(r["compile_seconds"] for r in ok)]
            if ok
            else None
        ),
        "second_start_seconds_range": (
            [min(r["second_start_seconds"] for r in ok), max(r["second_start_seconds"] for r in ok)]
            if ok
            else None
        ),
    }
    import jax

    sys.path.insert(0, str(Path(__file__).parent))
    from provenance import header, publish

    result = {
        **header("scaling"),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "algo": args.algo,
        "preset": args.preset,
        "results": results,
        "summary": summary,
    }
    publish(result, args.out, indent=2)


if __name__ == "__main__":
    main()
