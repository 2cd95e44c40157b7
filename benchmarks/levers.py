"""Levers on the speed of ``ippo`` at JaxMARL's IPPO settings (``peer.LVMARL_KEYS``), each
measured as an A/B pair in one process, in turns, written as JSON.

- ``actor_step``: one PPO actor step (forward, backward, Adam, diagnostics) in a loop of 48
  steps, microseconds per step, at minibatches of 512, 64 and 8 samples (512 is these
  settings' minibatch: the smaller ones show the fixed cost of a step); and the same without
  the input LayerNorm (``feature_norm=false``).
- ``agents_vmapped``: the whole update with each agent's actor step vmapped over the agents
  (``agent_batch=0``) against one agent after another (``agent_batch=1``, the CPU default).
- ``critic_values``: the advantages phase with the critics' values vmapped over the critics
  against computed one critic after another (lvmarl's choice).
- ``eigen_threads``: the 48 actor steps compiled with XLA's multi-threaded Eigen off
  against on.
- ``compile_split``: the first compile of one chunk program with one LLVM module
  (``xla_cpu_parallel_codegen_split_count=1``, lvmarl's option) against 32, wall-clock and
  processor seconds.
- ``compile_llvm_level``: the same at LLVM level 1 against XLA's default (3).
- ``noise_draws``: the compile of one rollout's action-noise draws (``step_randomness`` with
  ``agent_noise``), every draw of one dimension under one vmap over the steps' and agents'
  keys (lvmarl's, ``distributions.flat_draw``) against a vmap over the steps and one over
  the agents, each agent's draw of its [E, A] shape; seconds, each compile in a fresh
  process, in turns.

Each pair reports medians of ``--repeats`` timed calls and whether the two compute
bit-identical outputs. Compiles are timed in fresh subprocesses, in turns.

    python benchmarks/levers.py [--repeats 20] [--compiles 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from peer import LVMARL_KEYS, VARIANTS  # noqa: E402
from provenance import header, publish  # noqa: E402

STEPS = 48


def _learner(**keys):
    from lvmarl.config.engine import build
    from lvmarl.config.train import TrainConfig, make_task, with_task
    from lvmarl.training.learner import Learner

    values = {**LVMARL_KEYS, **VARIANTS["ippo"], "total_steps": 300000, **keys}
    values = {k: v for k, v in values.items() if k not in ("seeds", "compile_cache")}
    config = build(TrainConfig, values)
    task = make_task(config)
    return Learner(with_task(config, task), task)


def _digest(tree) -> str:
    import jax
    import numpy as np

    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        digest.update(np.asarray(leaf).tobytes())
    return digest.hexdigest()[:16]


def _in_turns(calls: dict, repeats: int) -> dict:
    """Median and minimum milliseconds of each call, timed in turns."""
    import jax

    for call in calls.values():
        jax.block_until_ready(call())
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            times[name].append(1000 * (time.perf_counter() - start))
    return {
        name: {"median_ms": round(statistics.median(t), 3), "min_ms": round(min(t), 3)}
        for name, t in times.items()
    }


def _actor_steps(learner, batch: int, options=None):
    """48 actor steps of one agent on random minibatches of ``batch`` samples, compiled."""
    import jax
    import jax.numpy as jnp

    from lvmarl.algorithms.types import ActorBatch

    state = learner.init(jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: x[0], state.actor_params)
    opt_state = jax.tree.map(lambda x: x[0], state.actor_opt_state)
    key = jax.random.PRNGKey(1)
    task = learner.task
    data = ActorBatch(
        obs=jax.random.normal(key, (STEPS, batch, task.obs_dim)),
        action_mask=jnp.ones((STEPS, batch, task.action_dim)),
        actions=jnp.zeros((STEPS, batch), jnp.int32),
        old_log_prob=jnp.full((STEPS, batch), -1.6),
        advantage=jax.random.normal(key, (STEPS, batch)),
        active=jnp.ones((STEPS, batch)),
    )

    def steps(params, opt_state, data):
        def one(carry, minibatch):
            weight = jnp.ones_like(minibatch.advantage)
            params, opt_state, metrics = learner.actor_step.update(*carry, minibatch, weight, 1e-3)
            return (params, opt_state), metrics

        return jax.lax.scan(one, (params, opt_state), data)

    compiled = jax.jit(steps).lower(params, opt_state, data).compile(compiler_options=options)
    return lambda: compiled(params, opt_state, data)


def actor_step(repeats: int) -> dict:
    default, plain = _learner(), _learner(feature_norm="false")
    calls = {f"{b} samples": _actor_steps(default, b) for b in (512, 64, 8)}
    calls["512 samples, feature_norm=false"] = _actor_steps(plain, 512)
    timed = _in_turns(calls, repeats)
    return {
        name: {"us_per_step": round(1000 * t["median_ms"] / STEPS, 1)} for name, t in timed.items()
    }


def _iteration_inputs(learner):
    import jax

    from lvmarl.rollout.acting import Acting

    key = jax.random.PRNGKey(0)
    state = learner.init(key)
    acting = Acting(learner)
    _, trajectory = jax.jit(acting.rollout)(state, acting.init_rollout(key))
    return state, trajectory


def agents_vmapped(repeats: int) -> dict:
    import jax

    from lvmarl.algorithms.schemes import make_actor_scheme

    calls, digests = {}, {}
    for batch in (1, 0):
        learner = _learner()
        learner.agent_batch = batch
        learner.actor_scheme = make_actor_scheme(
            learner.spec,
            learner.actor_step,
            learner.policy,
            thresholds=learner.config.weight_clips(learner.num_agents),
            agent_batch=batch,
        )
        state, trajectory = _iteration_inputs(learner)
        update = jax.jit(learner.update).lower(state, trajectory).compile()
        name = "one agent after another" if batch else "vmapped over the agents"
        calls[name] = lambda u=update, s=state, t=trajectory: u(s, t)
        digests[name] = _digest(calls[name]())
    return _pair(calls, digests, repeats)


def critic_values(repeats: int) -> dict:
    import jax

    learner = _learner()
    state, trajectory = _iteration_inputs(learner)
    calls, digests = {}, {}
    for batch, name in ((1, "one critic after another"), (0, "vmapped over the critics")):
        learner.agent_batch = batch  # read when the values are traced
        # a new function each time, so that the values are traced again
        advantages = jax.jit(lambda s, t: learner.advantages(s, t)).lower(state, trajectory)
        advantages = advantages.compile()
        calls[name] = lambda a=advantages: a(state, trajectory)
        digests[name] = _digest(calls[name]())
    learner.agent_batch = 1
    return _pair(calls, digests, repeats)


def eigen_threads(repeats: int) -> dict:
    learner = _learner()
    calls = {
        "multi-threaded Eigen (default)": _actor_steps(learner, 512),
        "single-threaded Eigen": _actor_steps(learner, 512, {"xla_cpu_multi_thread_eigen": False}),
    }
    digests = {name: _digest(call()) for name, call in calls.items()}
    return _pair(calls, digests, repeats)


def noise_draws_once(form: str) -> dict:
    """In this process: compile one rollout's action-noise draws in ``form`` ("flat draws" or
    "draws of their shape"); seconds and the digest of the draws."""
    import jax

    from lvmarl.rollout.acting import Acting
    from lvmarl.rollout.jax_rollout import agent_noise, step_randomness

    learner = _learner()
    key = jax.random.PRNGKey(0)
    params = learner.agent_params(learner.init(key).actor_params)
    observation = Acting(learner).init_rollout(key).observation
    steps, envs = learner.config.rollout_len, learner.config.n_envs
    agents, actions = learner.num_agents, learner.task.action_dim

    def flat(key):
        draw = lambda keys: agent_noise(learner.policy, params, observation, keys)  # noqa: E731
        return step_randomness(key, steps, draw, envs)

    def shaped(key):
        def per_step(step_key):
            key_act, key_env = jax.random.split(step_key)
            agent_keys = jax.random.split(key_act, agents)
            noise = jax.vmap(lambda k: jax.random.gumbel(k, (envs, actions)))(agent_keys)
            return noise, jax.random.split(key_env, envs)

        return jax.vmap(per_step)(jax.random.split(key, steps))

    draw = {"flat draws": flat, "draws of their shape": shaped}[form]
    lowered = jax.jit(draw).lower(key)
    start = time.perf_counter()
    compiled = lowered.compile()
    return {"seconds": round(time.perf_counter() - start, 3), "digest": _digest(compiled(key))}


def noise_draws(compiles: int) -> dict:
    """The two forms of ``noise_draws_once``, each compiled in fresh processes, in turns."""
    forms = {form: form for form in ("flat draws", "draws of their shape")}
    return _in_fresh_processes("--noise-draws-once", forms, compiles)


def _pair(calls: dict, digests: dict, repeats: int) -> dict:
    timed = _in_turns(calls, repeats)
    return {
        "timings": timed,
        "bit_identical": len(set(digests.values())) == 1,
    }


def compile_once(options: dict) -> dict:
    """In this process: trace and compile the ippo chunk program of 10 iterations with
    ``options``; seconds and the digest of 10 iterations' outputs."""
    import jax
    import jax.numpy as jnp

    from lvmarl.training.program import TrainingProgram
    from lvmarl.training.seeds import seed_keys

    learner = _learner()
    program = TrainingProgram(learner)
    keys = seed_keys(learner.config)[:1]
    states, rollouts = learner.init_seeds(keys), program.acting.init_rollout_seeds(keys)

    def chunk(states, rollouts, count):
        return program.run_chunk(states, rollouts, 10, count)

    count = jnp.asarray(10, jnp.int32)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    processor = usage.ru_utime + usage.ru_stime
    start = time.perf_counter()
    compiled = jax.jit(chunk).lower(states, rollouts, count).compile(compiler_options=options)
    seconds = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "seconds": round(seconds, 2),
        "processor_seconds": round(usage.ru_utime + usage.ru_stime - processor, 2),
        "digest": _digest(compiled(states, rollouts, count)),
    }


def _in_fresh_processes(flag: str, arguments: dict[str, str], compiles: int) -> dict:
    """``compiles`` runs of this script with ``flag`` and each named argument, in turns, each
    in a fresh process (so nothing is compiled already); their results, the median seconds and
    whether every run computed the same digest."""
    runs: dict[str, list[dict]] = {name: [] for name in arguments}
    for _ in range(compiles):
        for name, argument in arguments.items():
            command = [sys.executable, __file__, flag, argument]
            done = subprocess.run(command, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
    return {
        "runs": runs,
        "median_seconds": {
            name: statistics.median(r["seconds"] for r in rs) for name, rs in runs.items()
        },
        "bit_identical": len({r["digest"] for rs in runs.values() for r in rs}) == 1,
    }


def compile_pair(options: dict[str, dict], compiles: int) -> dict:
    arguments = {name: json.dumps(value) for name, value in options.items()}
    result = _in_fresh_processes("--compile-once", arguments, compiles)
    result["median_processor_seconds"] = {
        name: statistics.median(r["processor_seconds"] for r in rs)
        for name, rs in result["runs"].items()
    }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--compiles", type=int, default=3, help="compiles per option")
    parser.add_argument("--compile-once", help=argparse.SUPPRESS)
    parser.add_argument("--noise-draws-once", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.compile_once is not None:
        print(json.dumps(compile_once(json.loads(args.compile_once))))
        return
    if args.noise_draws_once is not None:
        print(json.dumps(noise_draws_once(args.noise_draws_once)))
        return
    level = "xla_backend_optimization_level"
    split = "xla_cpu_parallel_codegen_split_count"
    result = {
        **header("levers"),
        "settings": {**LVMARL_KEYS, **VARIANTS["ippo"]},
        "actor_step": actor_step(args.repeats),
        "agents_vmapped": agents_vmapped(args.repeats),
        "critic_values": critic_values(args.repeats),
        "eigen_threads": eigen_threads(args.repeats),
        "compile_split": compile_pair(
            {"one module": {level: 3, split: 1}, "32 modules": {level: 3, split: 32}},
            args.compiles,
        ),
        "compile_llvm_level": compile_pair(
            {"level 1": {level: 1, split: 1}, "level 3": {level: 3, split: 1}}, args.compiles
        ),
        "noise_draws": noise_draws(max(args.compiles, 5)),
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()
