"""Where one training iteration's time goes, phase by phase, written as JSON.

Each phase of one seed's iteration is compiled on its own and timed on the same inputs:

- ``rollout``: ``rollout_len`` steps of the JAX task's environments under the policies;
- ``advantages``: the critics' values of the trajectory and its successors, and GAE;
- ``actors``: the algorithm's scheme over all actors (epochs x minibatches, its diagnostics);
- ``critics``: the critics' epochs x minibatches;
- ``update``: all of the update (values, GAE, actors, critics, metrics) as one program;
- ``iteration``: rollout then update, as one program (what a chunk repeats with
  ``overlap=false``);
- ``shuffles``: the epochs' sample orders of both sides, drawn from the state's key alone
  (``Learner.draw_shuffles``, a program of its own with ``overlap=true``);
- ``sides_overlapped``: the actors' and the critics' programs called at once from two threads
  (``training/overlap.py``), from the inputs that ``Learner.prepare`` made and the drawn
  shuffles;
- ``iteration_overlapped``: the shuffles drawn on a worker thread while the rollout with
  ``prepare`` runs as one program, then the two sides at once (what ``lvmarl train`` runs on a
  CPU, ``overlap=true``).

A phase's time is the median of ``--repeats`` calls, each waited for. The phases compiled apart
are not fused with their neighbours, so their sum can differ a little from ``iteration``.
The default settings are those of ``benchmarks/peer.py`` (JaxMARL's IPPO on MPE simple_spread);
``--keys`` overrides any of them.

    python benchmarks/phases.py [--algos mappo,ippo,ippo-shared] [--repeats 20]
        [--keys n_envs=16,rollout_len=128] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import Future
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from peer import LVMARL_KEYS, VARIANTS  # noqa: E402
from provenance import header, publish  # noqa: E402


def _median_seconds(fn, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # first call: allocation
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(variant: str, keys: dict, repeats: int) -> dict:
    """Each phase of ``variant``'s first iteration (fresh state), in milliseconds."""
    import jax

    from lvmarl.config.engine import build
    from lvmarl.config.train import TrainConfig
    from lvmarl.envs import make
    from lvmarl.runs.program_store import compile_together
    from lvmarl.training.learner import Learner
    from lvmarl.training.overlap import OverlappedUpdate, side_lowerings
    from lvmarl.training.program import TrainingProgram

    values = {**LVMARL_KEYS, **VARIANTS[variant], **keys}
    values = {k: v for k, v in values.items() if k not in ("seeds", "compile_cache")}
    values["total_steps"] = int(values["n_envs"]) * int(values["rollout_len"]) * 10
    config = build(TrainConfig, values)
    task = make(config.env, action_space=config.action_space, episode_length=config.episode_length)
    learner = Learner(config, task)
    program = TrainingProgram(learner)
    key = jax.random.PRNGKey(0)
    state = learner.init(key)
    rollout_state = program.acting.init_rollout(key)
    _, trajectory = jax.jit(program.acting.rollout)(state, rollout_state)
    critic_outputs, values_, advantages, returns = jax.jit(learner.advantages)(state, trajectory)

    def actors(state, trajectory, advantages):
        data = learner._actor_data(trajectory, advantages)
        order = jax.numpy.arange(learner.num_agents)
        return learner.actor_scheme(
            state.actor_params, state.actor_opt_state, data, order, state.key, 1e-3
        )

    def critics(state, trajectory, critic_outputs, returns):
        batch = learner.critic_batch(trajectory, critic_outputs, returns)
        return learner.train_critics(state, batch, state.key, 1e-3)

    agent_advantages = jax.numpy.broadcast_to(
        advantages, values_.shape[:-1] + (learner.num_agents,)
    )
    phases = {
        "rollout": (program.acting.rollout, (state, rollout_state)),
        "advantages": (learner.advantages, (state, trajectory)),
        "actors": (actors, (state, trajectory, agent_advantages)),
        "critics": (critics, (state, trajectory, critic_outputs, returns)),
        "update": (learner.update, (state, trajectory)),
        "iteration": (program.iteration, (state, rollout_state)),
    }
    result = {"variant": variant, "keys": {**VARIANTS[variant], **keys}}
    compile_seconds = {}
    for name, (fn, args) in phases.items():
        start = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_seconds[name] = round(time.perf_counter() - start, 2)
        result[f"{name}_ms"] = round(1000 * _median_seconds(compiled, args, repeats), 2)

    # the overlapped iteration, on states of one seed stacked as a run's [1, ...]: the shuffles
    # alone, the two sides given them, and the iteration with the shuffles drawn beside the
    # rollout (as JaxBackend runs it)
    states, rollout_states = jax.tree.map(lambda x: x[None], (state, rollout_state))
    lowerings = {
        "front": lambda _: program.lower_rollout_and_prepare(states, rollout_states),
        **side_lowerings(learner, lambda lowered: (states, lowered["front"].out_info[1])),
    }
    compiled = compile_together(lowerings)
    front, overlapped = compiled["front"], OverlappedUpdate(compiled)
    _, inputs = front(states, rollout_states)
    shuffles = compiled["shuffles"](states)

    def drawn(states):
        future = Future()
        future.set_result(shuffles)
        return future

    def iteration_overlapped(states, rollout_states):
        future = overlapped.shuffle(states)
        return overlapped(states, front(states, rollout_states)[1], future)

    timed = {
        "shuffles": (compiled["shuffles"], (states,)),
        "sides_overlapped": (lambda s, i: overlapped(s, i, drawn(s)), (states, inputs)),
        "iteration_overlapped": (iteration_overlapped, (states, rollout_states)),
    }
    for name, (fn, args) in timed.items():
        result[f"{name}_ms"] = round(1000 * _median_seconds(fn, args, repeats), 2)
    overlapped.close()
    result["compile_seconds"] = compile_seconds
    result["env_steps_per_iteration"] = config.batch_size
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="mappo,ippo,ippo-shared", help="peer.py's variants")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--keys", default="", help="k=v,k=v overrides of the settings")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    keys = dict(item.split("=", 1) for item in args.keys.split(",") if item)
    rows = []
    for variant in args.algos.split(","):
        rows.append(measure(variant, keys, args.repeats))
        print(json.dumps(rows[-1]), file=sys.stderr)
    result = {
        **header("phases"),
        "settings": LVMARL_KEYS,
        "phases": rows,
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()
