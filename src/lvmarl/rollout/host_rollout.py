"""Rollouts and evaluation of host tasks: environments stepped from Python, actions from the
compiled policy, transitions written into preallocated arrays.

``HostRollout.collect`` produces exactly the ``Transition`` a JAX task's compiled rollout
produces (leading axes [S, T, E]), so the same compiled ``Learner.update_seeds`` trains on it.
Seed s owns environments s·E … s·E+E−1, reset with seeds ``env_seed(s, e)``. A checkpoint
holds their complete states (``save_environments``), so a resumed run steps on exactly where the
uninterrupted one was; environments that cannot be saved are re-created at the resumed
iteration k and reset with ``env_seed(s, e, k)`` (fresh episodes; docs/checkpoints.md).

With recurrent networks the hidden states and episode-start flags are carried from step to
step and stored in every transition, as a JAX task's rollout does
(``rollout.recurrent_rollout``), and the same chunked update trains on them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.envs.base import Observation, Outcome
from lvmarl.envs.host import HostEnv, HostTask
from lvmarl.rollout.acting import Acting, rollout_key
from lvmarl.rollout.host_vector import HostVector
from lvmarl.rollout.jax_rollout import Transition

# Environment seeds of different training seeds and evaluations never coincide.
_SEED_STRIDE = 100_003
_EVAL_OFFSET = 1_000_000_007
_ITERATION_STRIDE = 7_919_993


def env_seed(seed: int, env: int, iteration: int = 0) -> int:
    """The reset seed of training environment ``env`` of training seed ``seed`` when the
    environments are created at ``iteration`` (0 at the start, k when resumed at k)."""
    return (seed * _SEED_STRIDE + env + iteration * _ITERATION_STRIDE) % (2**31 - 1)


def eval_seed(seed: int, evaluation: int, episode: int) -> int:
    """The reset seed of evaluation episode ``episode`` of evaluation number ``evaluation``."""
    return (_EVAL_OFFSET + (seed * 7919 + evaluation) * _SEED_STRIDE + episode) % (2**31 - 1)


def _split_seeds(observation: Observation, seeds: int) -> Observation:
    """[S·E, ...] -> [S, E, ...]."""
    return Observation(*(x.reshape((seeds, -1) + x.shape[1:]) for x in observation))


def _empty(shape: tuple[int, ...], parts: Observation) -> Observation:
    return Observation(*(np.zeros(shape + x.shape[2:], x.dtype) for x in parts))


class HostRollout:
    """The training environments of every seed and the buffers of one iteration.

    learner: the run's ``Learner``; seeds: the training seeds (one [E] block of environments
    each); keys: their PRNG keys [S, 2]; workers: worker processes (0: step in this process);
    iteration: the iteration the environments are created at (their reset seeds depend on it).
    ``state()`` (the action-sampling keys [S, 2] and, for recurrent networks, the hidden states
    and start flags) and ``save_environments()`` are part of a checkpoint.
    """

    def __init__(
        self,
        task: HostTask,
        learner: Any,
        seeds: Sequence[int],
        keys: jax.Array,
        workers: int,
        iteration: int = 0,
    ):
        config = learner.config
        self.seeds = len(seeds)
        self.n_envs = config.n_envs
        self.length = config.rollout_len
        self.task = task
        factories = [task.make_env] * (self.seeds * self.n_envs)
        self.vector = HostVector(factories, workers)
        first = self.vector.reset(
            [env_seed(s, e, iteration) for s in seeds for e in range(self.n_envs)]
        )
        self.observation = _split_seeds(first, self.seeds)
        self.key = jax.vmap(rollout_key)(keys)
        self.recurrent = learner.recurrent
        acting = Acting(learner)
        # recurrent: the hidden states before the next step and its episode-start flags
        self.memory = acting.fresh_memory((self.seeds, self.n_envs))
        self._fresh_memory = dict(self.memory)

        def policy_step(actor_params, critic_params, observation, memory, keys):
            keys, act_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
            actions, log_prob, memory = acting.act_seeds(
                actor_params, observation, memory, act_keys, False, critic_params
            )
            return actions, log_prob, memory, keys

        self._policy_step = jax.jit(policy_step)
        self.seconds = {"env_step": 0.0, "policy": 0.0}
        shape = (self.seeds, self.length, self.n_envs)
        n, a = task.num_agents, task.action_dim
        self._buffers = Transition(
            observation=_empty(shape, self.observation),
            actions=np.zeros(shape + (n, a), np.float32),
            log_prob=np.zeros(shape + (n,), np.float32),
            reward=np.zeros(shape, np.float32),
            terminated=np.zeros(shape, bool),
            truncated=np.zeros(shape, bool),
            final_observation=_empty(shape, self.observation),
            episode_return=np.zeros(shape, np.float32),
            # Host tasks report no outcomes (wins, deaths): they stay zero.
            outcome=Outcome(
                length=np.zeros(shape, np.int32),
                won=np.zeros(shape, np.float32),
                dead_fraction=np.zeros(shape, np.float32),
            ),
        )
        if self.recurrent:
            self._buffers = self._buffers._replace(
                **{name: np.zeros(shape + x.shape[2:], x.dtype) for name, x in self.memory.items()}
            )

    def trajectory_shapes(self) -> Transition:
        """Shapes and dtypes of ``collect``'s result (to compile the update ahead of time)."""
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), self._buffers)

    def warm_up(self, actor_params: Any, critic_params: Any = None) -> None:
        """Compile the policy call (so that compile time is measured apart)."""
        jax.block_until_ready(
            self._policy_step(actor_params, critic_params, self.observation, self.memory, self.key)
        )

    def collect(self, actor_params: Any, critic_params: Any = None) -> Transition:
        """``rollout_len`` steps of every environment; transitions [S, T, E, ...] (NumPy; the
        arrays are reused by the next call). critic_params [S, C, ...]: recurrent critics only
        (their hidden states advance with the rollout)."""
        b = self._buffers
        s, e = self.seeds, self.n_envs
        for t in range(self.length):
            start = time.perf_counter()
            for name, value in self.memory.items():  # as they were before the step
                getattr(b, name)[:, t] = np.asarray(value)
            actions, log_prob, self.memory, self.key = self._policy_step(
                actor_params, critic_params, self.observation, self.memory, self.key
            )
            actions = np.asarray(actions)
            b.log_prob[:, t] = np.asarray(log_prob)
            middle = time.perf_counter()
            result = self.vector.step(actions.reshape((s * e,) + actions.shape[2:]))
            self.seconds["env_step"] += time.perf_counter() - middle
            self.seconds["policy"] += middle - start
            for buffer, value in zip(b.observation, self.observation, strict=True):
                buffer[:, t] = value
            for buffer, value in zip(b.final_observation, result.final_observation, strict=True):
                buffer[:, t] = value.reshape(buffer.shape[:1] + buffer.shape[2:])
            b.actions[:, t] = actions
            b.reward[:, t] = result.reward.reshape(s, e)
            b.terminated[:, t] = result.terminated.reshape(s, e)
            b.truncated[:, t] = result.truncated.reshape(s, e)
            b.episode_return[:, t] = result.episode_return.reshape(s, e)
            self.observation = _split_seeds(result.observation, s)
            if self.recurrent:  # the next step starts an episode where this one ended one
                done = b.terminated[:, t] | b.truncated[:, t]
                self.memory = dict(self.memory, start=done.astype(np.float32))
        return b

    def state(self) -> dict[str, Any]:
        """The rollout's own state in a checkpoint: the action-sampling keys ``key`` [S, 2] and,
        for recurrent networks, the hidden states and start flags (``Acting.fresh_memory``)."""
        return {"key": self.key, **self.memory}

    def load_state(self, state: dict[str, Any]) -> None:
        """Continue from ``state()``'s values."""
        self.key = state["key"]
        self.memory = {name: state[name] for name in self.memory}

    def save_environments(self) -> dict[str, np.ndarray]:
        """Every environment's complete state, as flat arrays a checkpoint holds: the bytes of
        each environment's state (``snapshots`` [B] uint8, ``snapshot_sizes`` [S·E] int64), the
        returns of the episodes under way (``episode_return`` [S, E] float64) and the
        observation the next step acts on (its fields, [S, E, ...]). Raises ``EnvStateError``
        where an environment cannot be saved."""
        states, returns = self.vector.save_state()
        return {
            "snapshots": np.frombuffer(b"".join(states), np.uint8),
            "snapshot_sizes": np.array([len(x) for x in states], np.int64),
            "episode_return": returns.reshape(self.seeds, self.n_envs),
            **{name: np.asarray(x) for name, x in self.observation._asdict().items()},
        }

    def load_environments(self, saved: dict[str, np.ndarray] | None) -> None:
        """Continue from ``save_environments``'s arrays: every environment steps on from
        where the saved one was. None: the environments keep the fresh episodes they were
        created with, and the recurrent memory starts afresh with them."""
        if saved is None:
            self.memory = dict(self._fresh_memory)
            return
        data = np.asarray(saved["snapshots"], np.uint8).tobytes()
        ends = np.cumsum(np.asarray(saved["snapshot_sizes"], np.int64))
        states = [data[a:b] for a, b in zip(np.concatenate([[0], ends[:-1]]), ends, strict=True)]
        returns = np.asarray(saved["episode_return"], np.float64).reshape(-1)
        self.vector.load_state(states, returns)
        self.observation = Observation(*(np.asarray(saved[name]) for name in Observation._fields))

    def close(self) -> None:
        self.vector.close()


@dataclass(frozen=True)
class Film:
    """The evaluation episode to film: episode ``episode`` of the seed at position
    ``seed_index``, played in ``env`` (one of the task's render environments, whose ``render()``
    returns an RGB frame [H, W, 3]), at most ``steps`` frames (None: the whole episode)."""

    seed_index: int
    episode: int
    env: HostEnv
    steps: int | None = None


@dataclass(frozen=True)
class Filmed:
    """A filmed episode: one frame per step [H, W, 3], taken before the step's action (at most
    ``Film.steps``), the reward of every step of the episode [T] and its team return (summed
    in float64 as the evaluation sums it)."""

    frames: list[np.ndarray]
    rewards: np.ndarray
    episode_return: float


class _Recording:
    """What an evaluation block records of its filmed episode."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []
        self.rewards: list[np.floating] = []


def block_key(key: jax.Array, block: int) -> jax.Array:
    """The key of block ``block`` of an evaluation whose key is ``key``: block 0 uses ``key``
    itself (a run's own evaluation is one block), block b > 0 folds b into it."""
    return key if block == 0 else jax.random.fold_in(key, block)


class HostEvaluator:
    """Evaluation on host environments: fresh episodes per seed, each in its own environment,
    the team return summed over the episode; the policies' modes (``deterministic``) or
    actions sampled with keys drawn from ``key`` and the evaluation number.

    The episodes are played in blocks of ``episodes`` (a run's ``eval_episodes``) per seed, the
    blocks of every seed stepped together by one policy call on observations [S, episodes]:
    episode j is played in block j // episodes at position j % episodes, reset with
    ``eval_seed(seed, evaluation, j)``. The compiled policy's rounding depends on the shape of
    its batch (1e-9 in an action, which MuJoCo's dynamics grow into a different return), so
    this fixed layout makes episode j's return the same however many episodes are asked for,
    and the first block is the run's own evaluation. Fewer episodes than a block still play
    the whole block.

    film: an episode to film (``film_episode``); its environment takes that episode's place in
    the block, so the film is of the evaluated episode itself (it needs ``workers=0``).
    """

    def __init__(
        self,
        task: HostTask,
        learner: Any,
        seeds: Sequence[int],
        episodes: int,
        workers: int,
        deterministic: bool = True,
        key: jax.Array | None = None,
        film: Film | None = None,
    ):
        self.seed_ids = list(seeds)
        self.episodes = episodes
        self.task = task
        self.deterministic = deterministic
        self.key = jax.random.PRNGKey(0) if key is None else key
        self.film = film
        factories = [task.make_env] * (len(seeds) * episodes)
        if film is not None:
            if workers != 0:
                raise ValueError("a filmed evaluation steps its environments here: workers=0")
            if not 0 <= film.seed_index < len(seeds) or film.episode < 0:
                raise ValueError(f"no episode {film.episode} of seed index {film.seed_index}")
            factories[self._film_slot()] = lambda: film.env
        self.vector = HostVector(factories, workers)

        # recurrent actors: their hidden states and start flags [S, episodes], reset with the
        # environments, carried from step to step (as ``rollout.evaluate_episodes`` does)
        acting = Acting(learner)
        memory = acting.fresh_memory((len(seeds), episodes))
        self._memory = {name: memory[name] for name in ("actor_hidden", "start") if name in memory}

        def policy(actor_params, observation, memory, keys):
            keys, act_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
            actions, _, memory = acting.act_seeds(
                actor_params, observation, memory, act_keys, deterministic
            )
            return actions, memory, keys

        self._act = jax.jit(policy)

    def _film_slot(self) -> int:
        assert self.film is not None
        return self.film.seed_index * self.episodes + self.film.episode % self.episodes

    def episode_returns(
        self, actor_params: Any, evaluation: int, episodes: int | None = None
    ) -> np.ndarray:
        """Team returns [S, episodes] of evaluation number ``evaluation`` (``episodes``: the
        block size by default)."""
        return self._play(actor_params, evaluation, episodes, None)

    def film_episode(
        self, actor_params: Any, evaluation: int, episodes: int | None = None
    ) -> tuple[np.ndarray, Filmed]:
        """``episode_returns`` and the film of the ``Film`` episode (one of these episodes)."""
        film = self.film
        if film is None or film.episode >= (episodes or self.episodes):
            raise ValueError("film_episode needs a Film of one of the episodes evaluated")
        recording = _Recording()
        returns = self._play(actor_params, evaluation, episodes, recording)
        total = 0.0
        for reward in recording.rewards:  # the evaluation's own float64 sum, in its order
            total += float(reward)
        rewards = np.asarray(recording.rewards, np.float32)
        return returns, Filmed(recording.frames, rewards, total)

    def _play(
        self, actor_params: Any, evaluation: int, episodes: int | None, recording: _Recording | None
    ) -> np.ndarray:
        s, k = len(self.seed_ids), self.episodes
        episodes = episodes or k
        key = jax.random.fold_in(self.key, evaluation)
        blocks = []
        for block in range(-(-episodes // k)):
            seeds = [
                eval_seed(seed, evaluation, block * k + j)
                for seed in self.seed_ids
                for j in range(k)
            ]
            filmed = recording is not None and self.film.episode // k == block
            keys = jax.random.split(block_key(key, block), s)
            blocks.append(
                self._play_block(actor_params, seeds, keys, recording if filmed else None)
            )
        return np.concatenate(blocks, axis=1)[:, :episodes]

    def _play_block(
        self, actor_params: Any, seeds: list[int], keys: jax.Array, recording: _Recording | None
    ) -> np.ndarray:
        """One block: team returns [S, block] of the episodes reset with ``seeds``."""
        s, k = len(self.seed_ids), self.episodes
        slot = None if recording is None else self._film_slot()
        limit = self.task.episode_length
        if recording is not None and self.film.steps is not None:
            limit = self.film.steps
        observation = self.vector.reset(seeds)
        memory = self._memory
        total = np.zeros((s * k,), np.float64)
        running = np.ones((s * k,), bool)
        for t in range(self.task.episode_length):
            if slot is not None and running[slot] and t < limit:
                recording.frames.append(np.asarray(self.film.env.render()))
            actions, memory, keys = self._act(
                actor_params, _split_seeds(observation, s), memory, keys
            )
            actions = np.asarray(actions)
            result = self.vector.step(actions.reshape((s * k,) + actions.shape[2:]))
            if slot is not None and running[slot]:
                recording.rewards.append(result.reward[slot])
            total += np.where(running, result.reward, 0.0)
            done = result.terminated | result.truncated
            running &= ~done
            if not running.any():
                break
            observation = result.observation
            if memory:
                memory = dict(memory, start=done.reshape(s, k).astype(np.float32))
        return total.reshape(s, k)

    def __call__(self, actor_params: Any, evaluation: int) -> np.ndarray:
        """Mean team return per seed [S] of evaluation number ``evaluation``."""
        return self.episode_returns(actor_params, evaluation).mean(axis=1).astype(np.float32)

    def close(self) -> None:
        self.vector.close()
