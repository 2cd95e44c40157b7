"""Register a PettingZoo parallel environment and step it (or train on it with --train).

    python examples/pettingzoo_simple_spread.py            # register, then random actions
    python examples/pettingzoo_simple_spread.py --train    # clip-HAPPO on it

No script is needed to train on it: ``make_env`` below is a factory that the command line
calls by name (from the repository's root, where ``examples`` can be imported):

    lvmarl train env=pettingzoo:examples.pettingzoo_simple_spread:make_env:clip_actions=true
    lvmarl train env=pettingzoo:examples.pettingzoo_simple_spread:make_env:N=3:clip_actions=true

Needs the "pettingzoo" extra: pip install -e '.[pettingzoo]'. See docs/pettingzoo.md.
"""

from __future__ import annotations

import argparse
import functools

import numpy as np

from lvmarl.envs import make
from lvmarl.envs.pettingzoo import register_pettingzoo, simple_spread_env

NAME = "mine/spread5"


def make_env(N: int = 5):  # noqa: N803 (mpe2's argument name)
    """mpe2's simple_spread with ``N`` agents, a PettingZoo ParallelEnv: what
    ``env=pettingzoo:examples.pettingzoo_simple_spread:make_env`` builds (``:N=3`` passes N).
    Its continuous actions live in [0, 1]; ``:clip_actions=true`` clips the policy's actions
    to them, as mpe2 would, without mpe2's warning for each one."""
    return simple_spread_env(N=N)


def register() -> None:
    # env_fn must be picklable (workers may build environments in other processes): a
    # module-level function or a functools.partial of one, never a lambda. clip_actions:
    # mpe2 would clip out-of-bounds actions itself, but with a warning every time.
    register_pettingzoo(
        NAME, functools.partial(simple_spread_env, N=5), reward="sum", clip_actions=True
    )


def random_episodes(episodes: int, seed: int) -> None:
    task = make(NAME)
    print(
        f"{task.name}: {task.num_agents} agents, obs {task.agent_obs_dims}, "
        f"state {task.state_dim}, actions {task.action_dim} "
        f"({'discrete' if task.discrete else 'continuous'}), {task.episode_length} steps"
    )
    env = task.make_env()
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        observation = env.reset(seed=seed + episode)
        team_return, steps, done = 0.0, 0, False
        while not done:
            # Padded [N, A] actions; mpe2's continuous actions live in [0, 1].
            actions = rng.uniform(0.0, 1.0, observation.action_mask.shape).astype(np.float32)
            result = env.step(actions * observation.action_mask)
            team_return += result.reward
            steps += 1
            observation = result.observation
            done = result.terminated or result.truncated
        ending = "terminated" if result.terminated else "truncated"
        print(f"episode {episode}: {steps} steps, {ending}, team return {team_return:.2f}")
    env.close()


def train_on_it(total_steps: int) -> None:
    from lvmarl.training.loop import train

    # The keys of `lvmarl train`; presets and defaults fill in the rest.
    summary = train(
        {
            "env": NAME,
            "algo": "clip_happo",
            "total_steps": total_steps,
            "n_envs": 8,
            "rollout_len": 200,
        }
    )
    print("final evaluation return:", summary.get("final_eval_return_mean"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", action="store_true", help="train clip-HAPPO on the env")
    parser.add_argument("--steps", type=int, default=200_000, help="training env steps")
    parser.add_argument("--episodes", type=int, default=2, help="random-action episodes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    register()
    random_episodes(args.episodes, args.seed)
    if args.train:
        train_on_it(args.steps)


if __name__ == "__main__":
    main()
