"""E host environments as one vector: automatic resets, episode returns, and optional worker
processes.

``HostVector.step`` takes actions [E, N, A] and returns NumPy arrays with a leading [E] axis in
the layout of ``base.StepResult``: the next observation (a fresh one where an episode ended),
the true final observation, the team reward, terminated, truncated and the return of the episode
that ended. With ``workers > 0`` the environments are split into that many contiguous blocks,
each stepped in its own process (MuJoCo releases no GIL, so threads would not help).

``save_state`` and ``load_state`` take and put back every environment's complete state
(``envs/snapshot.py``) and the returns of the episodes under way, from the worker processes
where there are some: a checkpoint holds them, so a resumed run steps on exactly as the
uninterrupted one.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from lvmarl.envs.base import Observation, StepResult
from lvmarl.envs.host import HostEnv
from lvmarl.envs.snapshot import EnvStateError, load_env, save_env


def _stack_observations(observations: Sequence[Observation]) -> Observation:
    return Observation(*(np.stack(parts) for parts in zip(*observations, strict=True)))


class _Block:
    """A contiguous block of environments with automatic resets, stepped in one process."""

    def __init__(self, factories: Sequence[Callable[[], HostEnv]]):
        self.envs = [make() for make in factories]
        self.returns = np.zeros((len(self.envs),), np.float64)
        self.current: list[Observation] = []

    def reset(self, seeds: Sequence[int | None]) -> Observation:
        self.current = [env.reset(seed=s) for env, s in zip(self.envs, seeds, strict=True)]
        self.returns[:] = 0.0
        return _stack_observations(self.current)

    def step(self, actions: np.ndarray) -> tuple[Observation, Observation, np.ndarray, ...]:
        finals, nexts = [], []
        count = len(self.envs)
        reward = np.zeros((count,), np.float32)
        terminated = np.zeros((count,), bool)
        truncated = np.zeros((count,), bool)
        episode_return = np.zeros((count,), np.float32)
        for e, env in enumerate(self.envs):
            result = env.step(actions[e])
            reward[e] = result.reward
            terminated[e] = result.terminated
            truncated[e] = result.truncated and not result.terminated
            self.returns[e] += result.reward
            episode_return[e] = self.returns[e]
            finals.append(result.observation)
            if terminated[e] or truncated[e]:
                # a fresh episode; the env's own generator continues (no new seed)
                nexts.append(env.reset(seed=None))
                self.returns[e] = 0.0
            else:
                nexts.append(result.observation)
        self.current = nexts
        return (
            _stack_observations(nexts),
            _stack_observations(finals),
            reward,
            terminated,
            truncated,
            episode_return,
        )

    def save(self) -> tuple[list[bytes], np.ndarray]:
        """Every environment's state and the returns of the episodes under way [E] (float64);
        raises ``EnvStateError``."""
        return [save_env(env) for env in self.envs], self.returns.copy()

    def load(self, states: Sequence[bytes], returns: np.ndarray) -> None:
        """Continue from ``save``'s states and returns."""
        self.envs = [load_env(env, data) for env, data in zip(self.envs, states, strict=True)]
        self.returns[:] = returns

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _worker(connection: Any, factories: Sequence[Callable[[], HostEnv]]) -> None:
    # Ctrl-C (the whole process group) and SIGTERM are the main process's to handle: it
    # finishes its chunk, which needs these workers, and then closes them.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    block = _Block(factories)
    try:
        while True:
            command, payload = connection.recv()
            if command == "step":
                connection.send(block.step(payload))
            elif command == "reset":
                connection.send(block.reset(payload))
            elif command == "save":
                try:
                    connection.send(block.save())
                except EnvStateError as error:  # the main process reports it
                    connection.send(error)
            elif command == "load":
                connection.send(block.load(*payload))
            elif command == "close":
                block.close()
                connection.send(None)
                return
    except (EOFError, KeyboardInterrupt):
        block.close()


class HostVector:
    """``len(factories)`` environments, stepped in this process (``workers=0``) or in
    ``workers`` processes, each owning a contiguous block."""

    def __init__(self, factories: Sequence[Callable[[], HostEnv]], workers: int = 0):
        self.num_envs = len(factories)
        workers = min(workers, self.num_envs)
        self.workers = workers
        if workers == 0:
            self._blocks = [_Block(factories)]
            self._bounds = [(0, self.num_envs)]
            self._connections: list[Any] = []
            self._processes: list[Any] = []
            return
        edges = np.linspace(0, self.num_envs, workers + 1).round().astype(int)
        self._bounds = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        context = mp.get_context("spawn")
        self._connections, self._processes = [], []
        for a, b in self._bounds:
            parent, child = context.Pipe()
            process = context.Process(
                target=_worker, args=(child, list(factories[a:b])), daemon=True
            )
            process.start()
            child.close()
            self._connections.append(parent)
            self._processes.append(process)

    def reset(self, seeds: Sequence[int | None]) -> Observation:
        """Reset every environment with its seed; observations [E, ...]."""
        if not self._connections:
            return self._blocks[0].reset(list(seeds))
        for connection, (a, b) in zip(self._connections, self._bounds, strict=True):
            connection.send(("reset", list(seeds[a:b])))
        return _concat_observations([c.recv() for c in self._connections])

    def step(self, actions: np.ndarray) -> StepResult:
        """actions [E, N, A] -> a ``StepResult`` of NumPy arrays with leading [E]."""
        if not self._connections:
            parts = [self._blocks[0].step(actions)]
        else:
            for connection, (a, b) in zip(self._connections, self._bounds, strict=True):
                connection.send(("step", actions[a:b]))
            parts = [c.recv() for c in self._connections]
        nexts, finals, reward, terminated, truncated, episode_return = zip(*parts, strict=True)
        return StepResult(
            observation=_concat_observations(nexts),
            final_observation=_concat_observations(finals),
            reward=np.concatenate(reward),
            terminated=np.concatenate(terminated),
            truncated=np.concatenate(truncated),
            episode_return=np.concatenate(episode_return),
        )

    def save_state(self) -> tuple[list[bytes], np.ndarray]:
        """Every environment's complete state (bytes, ``envs/snapshot.py``) and the returns of
        the episodes under way [E] (float64); raises ``EnvStateError`` (one line) if an
        environment cannot be saved."""
        if not self._connections:
            return self._blocks[0].save()
        for connection in self._connections:
            connection.send(("save", None))
        parts = [c.recv() for c in self._connections]
        for part in parts:
            if isinstance(part, EnvStateError):
                raise part
        states = [state for part in parts for state in part[0]]
        return states, np.concatenate([part[1] for part in parts])

    def load_state(self, states: Sequence[bytes], returns: np.ndarray) -> None:
        """Continue from ``save_state``'s states and returns (of environments of the same
        task, in the same order)."""
        if len(states) != self.num_envs:
            raise ValueError(f"{len(states)} environment states for {self.num_envs} environments")
        if not self._connections:
            self._blocks[0].load(states, returns)
            return
        for connection, (a, b) in zip(self._connections, self._bounds, strict=True):
            connection.send(("load", (list(states[a:b]), returns[a:b])))
        for connection in self._connections:
            connection.recv()

    def close(self) -> None:
        if not self._connections:
            self._blocks[0].close()
            return
        for connection in self._connections:
            try:
                connection.send(("close", None))
                connection.recv()
            except (BrokenPipeError, EOFError):
                pass
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()
        self._connections, self._processes = [], []

    def __enter__(self) -> HostVector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _concat_observations(parts: Sequence[Observation]) -> Observation:
    if len(parts) == 1:
        return parts[0]
    return Observation(*(np.concatenate(p) for p in zip(*parts, strict=True)))
