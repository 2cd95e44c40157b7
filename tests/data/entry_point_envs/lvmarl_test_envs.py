"""A tiny package for the tests of environments named from the command line
(tests/test_user_envs.py): its dist-info declares ``lvmarl.envs`` entry points, so putting this
folder on the path installs it without pip."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv


class Relay(ParallelEnv):
    """Two agents pass a counter on: each observes the step number, chooses 0 or 1, and the
    team is rewarded with the sum of the choices; every episode is ``max_cycles`` steps."""

    metadata = {"name": "relay"}

    def __init__(self, max_cycles: int = 3):
        self.possible_agents = ["first", "second"]
        self.agents: list[str] = []
        self.max_cycles = max_cycles
        self.t = 0

    def observation_space(self, agent):
        return spaces.Box(0.0, 100.0, (1,), np.float32)

    def action_space(self, agent):
        return spaces.Discrete(2)

    def _observations(self):
        return {a: np.array([self.t], np.float32) for a in self.agents}

    def reset(self, seed=None, options=None):
        self.t = 0
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        rewards = {a: float(actions[a]) for a in self.agents}
        done = self.t >= self.max_cycles
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        observations, infos = self._observations(), {a: {} for a in self.agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


def make_relay(steps: int = 3) -> Relay:
    return Relay(max_cycles=steps)


def make_nothing(steps: int = 3) -> dict:
    """Not a factory of environments: it returns a dict."""
    return {"steps": steps}


class TurnTaking(AECEnv):
    """An agent-by-agent (AEC) environment, which the adapter does not take."""

    metadata = {"name": "turn_taking"}


def make_turns() -> TurnTaking:
    return TurnTaking()


def make_broken():
    raise RuntimeError("the simulator is missing\nsecond line of the message")
