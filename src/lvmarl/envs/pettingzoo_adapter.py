"""Any PettingZoo ``ParallelEnv`` as a host task (docs/pettingzoo.md): the adapter, which the
registry builds on (``lvmarl.envs.pettingzoo`` adds ``register_pettingzoo`` on top of both).

- ``ParallelEnvAdapter``: one PettingZoo parallel environment as a ``HostEnv``: padded NumPy
  observations, a team reward, terminations kept apart from truncations, agents that leave
  the episode marked inactive.
- ``pettingzoo_task``: probe one environment for the static layout and build the ``HostTask``.
- ``simple_spread_env`` / ``mpe2_simple_spread_task``: mpe2's simple_spread with the
  reference's MPE settings, registered as ``pettingzoo/mpe2_simple_spread``.

``env_fn`` builds one fresh environment with no arguments. It travels inside the task's
``make_env`` to worker processes, so it must be picklable: a module-level function or a
``functools.partial`` of one (not a lambda, not a function defined inside another).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from lvmarl.envs.base import Observation
from lvmarl.envs.host import HostStep, HostTask, pad_observation

REWARDS = ("sum", "shared")
GLOBAL_STATES = ("auto", "state", "concat")
INSTALL_HINT = "pip install -e '.[pettingzoo]'"


def _obs_space(space: Any) -> Any:
    """The space of the observation proper: PettingZoo's ``{"observation", "action_mask"}``
    dictionaries carry it under "observation"."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict) and "observation" in space.spaces:
        return space["observation"]
    return space


def _flat_dim(space: Any) -> int:
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape))
    return int(spaces.flatdim(space))


class ParallelEnvAdapter:
    """A PettingZoo ``ParallelEnv`` as a ``HostEnv`` (see ``lvmarl.envs.host``).

    env_fn: () -> ParallelEnv, picklable when the adapter is built in worker processes.
    reward: "sum" (the team reward is the sum of the agents' rewards) or "shared" (the first
        agent's reward, for environments that already give every agent the team reward).
    global_state: "state" (``env.state()``), "concat" (every agent's flattened observation,
        concatenated, zeros for agents that left), or "auto" ("state" where the env implements
        it, found at the first reset; the choice is kept in ``global_state_mode``).
    max_steps: a time limit of the adapter's own, a truncation (None: only the env's).
    clip_actions: clip Box actions to the action space's bounds before sending them. Off by
        default: actions are sent as the policy produced them, and the env decides what an
        out-of-bounds action does.

    Layout: agents in ``possible_agents`` order. A ``Discrete(n)`` action is the index in
    column 0 of ``actions`` (cast to int); the action mask is 1 on the first n entries, times
    the env's own mask where the observation is a dict with "action_mask" or the agent's info
    has "action_mask". A Box action is the agent's first ``prod(shape)`` entries, reshaped;
    its mask is 1 on those entries. An agent that is no longer in ``env.agents`` gets zero
    observations, ``active`` 0 and its static mask, and no action is sent for it.
    """

    def __init__(
        self,
        env_fn: Callable[[], Any],
        reward: str = "sum",
        global_state: str = "auto",
        max_steps: int | None = None,
        clip_actions: bool = False,
    ):
        from gymnasium import spaces

        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if global_state not in GLOBAL_STATES:
            raise ValueError(f"global_state must be one of {GLOBAL_STATES}, got {global_state!r}")
        self.env = env_fn()
        self.reward_mode = reward
        self.global_state_mode = global_state
        self.max_steps = max_steps
        self.clip_actions = clip_actions
        self.agent_ids = tuple(self.env.possible_agents)
        self.agent_names = tuple(str(a) for a in self.agent_ids)
        self.num_agents = len(self.agent_ids)
        self._obs_spaces = [self.env.observation_space(a) for a in self.agent_ids]
        self._act_spaces = [self.env.action_space(a) for a in self.agent_ids]
        kinds = {type(s) for s in self._act_spaces}
        if all(isinstance(s, spaces.Discrete) for s in self._act_spaces):
            self.discrete = True
            self.agent_action_sizes = tuple(int(s.n) for s in self._act_spaces)
        elif all(isinstance(s, spaces.Box) for s in self._act_spaces):
            self.discrete = False
            self.agent_action_sizes = tuple(int(np.prod(s.shape)) for s in self._act_spaces)
        else:
            names = ", ".join(sorted(k.__name__ for k in kinds))
            raise ValueError(
                f"unsupported action spaces ({names}); every agent needs Discrete or every "
                "agent needs Box"
            )
        self.agent_obs_dims = tuple(_flat_dim(_obs_space(s)) for s in self._obs_spaces)
        self.obs_dim = max(self.agent_obs_dims)
        self.action_dim = max(self.agent_action_sizes)
        mask = np.zeros((self.num_agents, self.action_dim), np.float32)
        for i, size in enumerate(self.agent_action_sizes):
            mask[i, :size] = 1.0
        self.agent_action_mask = mask
        self._steps = 0
        self._done = True

    # -- observations --------------------------------------------------------------------

    def _flatten(self, i: int, value: Any) -> np.ndarray:
        from gymnasium import spaces

        space = _obs_space(self._obs_spaces[i])
        if isinstance(space, spaces.Box):
            flat = np.asarray(value, np.float32).reshape(-1)
        else:
            flat = np.asarray(spaces.flatten(space, value), np.float32)
        if flat.shape[0] != self.agent_obs_dims[i]:
            raise ValueError(
                f"agent {self.agent_names[i]!r} observed {flat.shape[0]} values, its "
                f"observation space has {self.agent_obs_dims[i]}"
            )
        return flat

    def _observe(
        self, observations: Mapping[Any, Any], infos: Mapping[Any, Any], active: np.ndarray
    ) -> Observation:
        agent_obs = []
        mask = self.agent_action_mask.copy()
        for i, agent in enumerate(self.agent_ids):
            value = observations.get(agent)
            if value is None:
                agent_obs.append(np.zeros((self.agent_obs_dims[i],), np.float32))
                continue
            env_mask = None
            if isinstance(value, Mapping) and "observation" in value:
                env_mask = value.get("action_mask")
                value = value["observation"]
            info = infos.get(agent)
            if env_mask is None and isinstance(info, Mapping):
                env_mask = info.get("action_mask")
            agent_obs.append(self._flatten(i, value))
            if self.discrete and env_mask is not None and active[i] > 0:
                n = self.agent_action_sizes[i]
                mask[i, :n] *= np.asarray(env_mask, np.float32).reshape(-1)[:n]
        return pad_observation(agent_obs, self._global_state(agent_obs), self.obs_dim, mask, active)

    def _global_state(self, agent_obs: list[np.ndarray]) -> np.ndarray:
        if self.global_state_mode == "auto":
            try:
                state = self.env.state()
            except (NotImplementedError, AttributeError):
                self.global_state_mode = "concat"
            else:
                self.global_state_mode = "state"
                return np.asarray(state, np.float32).reshape(-1)
        if self.global_state_mode == "state":
            return np.asarray(self.env.state(), np.float32).reshape(-1)
        return np.concatenate(agent_obs).astype(np.float32)

    # -- HostEnv ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> Observation:
        observations, infos = self.env.reset(seed=seed)
        self._steps = 0
        self._done = False
        present = set(self.env.agents)
        active = np.array([a in present for a in self.agent_ids], np.float32)
        return self._observe(observations, infos or {}, active)

    def _env_action(self, i: int, row: np.ndarray) -> Any:
        space = self._act_spaces[i]
        if self.discrete:
            return int(row[0]) + int(space.start)
        action = np.asarray(row[: self.agent_action_sizes[i]], space.dtype).reshape(space.shape)
        if self.clip_actions:
            action = np.clip(action, space.low, space.high).astype(space.dtype)
        return action

    def step(self, actions: np.ndarray) -> HostStep:
        """actions: [N, A] float32, padded (a discrete action is its index in column 0)."""
        if self._done:
            raise RuntimeError("step() after the episode ended; call reset() first")
        actions = np.asarray(actions)
        present = set(self.env.agents)
        live = [a for a in self.agent_ids if a in present]
        index = {a: i for i, a in enumerate(self.agent_ids)}
        joint = {a: self._env_action(index[a], actions[index[a]]) for a in live}
        observations, rewards, terminations, truncations, infos = self.env.step(joint)
        self._steps += 1

        if self.reward_mode == "sum":
            reward = float(sum(float(r) for r in rewards.values()))
        else:
            first = next((a for a in self.agent_ids if a in rewards), None)
            reward = float(rewards[first]) if first is not None else 0.0

        gone = not self.env.agents
        term_any = any(bool(terminations.get(a, False)) for a in live)
        trunc_any = any(bool(truncations.get(a, False)) for a in live)
        all_term = bool(live) and all(bool(terminations.get(a, False)) for a in live)
        # Agents that vanish without a truncation have no successor to bootstrap from.
        terminated = all_term or (gone and (term_any or not trunc_any))
        time_up = self.max_steps is not None and self._steps >= self.max_steps
        truncated = not terminated and (trunc_any or time_up)
        self._done = terminated or truncated

        # Active in the successor: still in the episode, or only cut by the time limit.
        active = np.array(
            [
                a in observations and a in live and not bool(terminations.get(a, False))
                for a in self.agent_ids
            ],
            np.float32,
        )
        observation = self._observe(observations, infos or {}, active)
        return HostStep(observation, reward, bool(terminated), bool(truncated))

    def get_state(self) -> dict[str, Any]:
        """The environment itself and the adapter's counters (``envs/snapshot.py`` saves them;
        ``set_state`` puts them back)."""
        return {"env": self.env, "steps": self._steps, "done": self._done}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue with the environment ``get_state`` saved (this one is closed)."""
        self.env.close()
        self.env = state["env"]
        self._steps, self._done = state["steps"], state["done"]

    def close(self) -> None:
        self.env.close()


# -- tasks -----------------------------------------------------------------------------------


def _env_max_cycles(env: Any) -> int | None:
    for holder in (env, getattr(env, "unwrapped", None)):
        value = getattr(holder, "max_cycles", None)
        if isinstance(value, int | np.integer) and value > 0:
            return int(value)
    return None


def _check_length(name: str, episode_length: int, max_cycles: Any) -> int:
    length = int(episode_length)
    if length < 1:
        raise ValueError(f"episode_length must be at least 1, got {episode_length}")
    if isinstance(max_cycles, int) and length > max_cycles:
        raise ValueError(
            f"episode_length={length} is longer than env {name!r}'s max_cycles={max_cycles}"
        )
    return length


def pettingzoo_task(
    name: str,
    env_fn: Callable[[], Any],
    *,
    discrete: bool | None = None,
    reward: str = "sum",
    global_state: str = "auto",
    episode_length: int | None = None,
    clip_actions: bool = False,
) -> HostTask:
    """Probe one environment (``env_fn()``, then a reset) and describe it as a ``HostTask``.

    discrete: None to take it from the action spaces; True/False is checked against them.
    episode_length: the episode's time limit. Default: the env's ``max_cycles`` attribute
        (on the env or on ``env.unwrapped``); required when the env has none. A shorter limit
        than ``max_cycles`` is enforced by the adapter, a longer one is refused.
    The other arguments are ``ParallelEnvAdapter``'s; "auto" global_state is resolved here, so
    every environment of the task uses the same global state.
    """
    probe = ParallelEnvAdapter(env_fn, reward=reward, global_state=global_state)
    try:
        first = probe.reset(seed=0)
        max_cycles = _env_max_cycles(probe.env)
    finally:
        probe.close()
    if discrete is not None and bool(discrete) != probe.discrete:
        kind = "discrete" if probe.discrete else "continuous (Box)"
        raise ValueError(f"env {name!r} has {kind} action spaces, but discrete={discrete}")
    if episode_length is None:
        if max_cycles is None:
            raise ValueError(
                f"env {name!r} has no max_cycles attribute: pass episode_length=<steps>"
            )
        episode_length = max_cycles
    length = _check_length(name, episode_length, max_cycles)
    resolved = probe.global_state_mode
    return HostTask(
        name=name,
        num_agents=probe.num_agents,
        agent_names=probe.agent_names,
        obs_dim=probe.obs_dim,
        state_dim=int(first.global_state.shape[0]),
        action_dim=probe.action_dim,
        discrete=probe.discrete,
        episode_length=length,
        agent_action_mask=probe.agent_action_mask,
        agent_obs_dims=probe.agent_obs_dims,
        make_env=functools.partial(
            ParallelEnvAdapter,
            env_fn,
            reward=reward,
            global_state=resolved,
            max_steps=length,
            clip_actions=clip_actions,
        ),
        info={
            "source": "pettingzoo",
            "reward": reward,
            "global_state": resolved,
            "agent_action_sizes": probe.agent_action_sizes,
            "env_max_cycles": max_cycles,
            "clip_actions": clip_actions,
        },
    )


def with_episode_length(task: HostTask, episode_length: int | None) -> HostTask:
    """``task`` with another time limit (None: unchanged); never longer than the env's own."""
    if episode_length is None or int(episode_length) == task.episode_length:
        return task
    max_cycles = task.info.get("env_max_cycles")
    length = _check_length(task.name, episode_length, max_cycles)
    make_env = task.make_env
    assert isinstance(make_env, functools.partial)
    return dataclasses.replace(
        task,
        episode_length=length,
        make_env=functools.partial(
            make_env.func, *make_env.args, **{**make_env.keywords, "max_steps": length}
        ),
    )


def check_options(
    task: HostTask, action_space: str = "default", obs_mode: str = "default", obsk: int = 1
) -> None:
    """Refuse the factory options a PettingZoo task cannot honour (one-line ValueErrors)."""
    if obs_mode != "default":
        raise ValueError(f"env {task.name!r} has no obs_mode option (got obs_mode={obs_mode!r})")
    if obsk != 1:
        raise ValueError(f"env {task.name!r} has no obsk option (got obsk={obsk})")
    kind = "discrete" if task.discrete else "continuous"
    if action_space not in ("default", kind):
        raise ValueError(
            f"env {task.name!r} has {kind} actions; action_space={action_space!r} is not "
            "available (register another env_fn for it)"
        )


# -- mpe2 simple_spread ----------------------------------------------------------------------

MPE2_SPREAD = "pettingzoo/mpe2_simple_spread"


def simple_spread_env(
    N: int = 3,  # noqa: N803 (mpe2's argument name)
    local_ratio: float = 0.5,
    max_cycles: int = 25,
    continuous_actions: bool = True,
) -> Any:
    """mpe2's simple_spread as a parallel env, with the reference's MPE settings by default
    (3 agents, 25-step episodes ended by truncation, continuous actions)."""
    try:
        from mpe2 import simple_spread_v4 as spread
    except ImportError:
        from mpe2 import simple_spread_v3 as spread
    return spread.parallel_env(
        N=N, local_ratio=local_ratio, max_cycles=max_cycles, continuous_actions=continuous_actions
    )


def mpe2_simple_spread_task(
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
) -> HostTask:
    """The factory of ``pettingzoo/mpe2_simple_spread``: continuous actions by default,
    ``action_space="discrete"`` for mpe2's Discrete(5). Every agent's reward is summed into
    the team reward; Box actions are clipped to [0, 1] here, as mpe2's own wrapper would,
    without its warning on every out-of-bounds action."""
    try:
        import gymnasium  # noqa: F401
        import mpe2  # noqa: F401
        import pettingzoo  # noqa: F401
    except ImportError as error:
        raise ValueError(
            f"env {MPE2_SPREAD!r} needs pettingzoo and mpe2: {INSTALL_HINT} ({error})"
        ) from None
    if action_space not in ("default", "continuous", "discrete"):
        raise ValueError(
            f"env {MPE2_SPREAD!r}: action_space must be continuous or discrete, "
            f"got {action_space!r}"
        )
    continuous = action_space != "discrete"
    task = pettingzoo_task(
        MPE2_SPREAD,
        functools.partial(simple_spread_env, continuous_actions=continuous),
        reward="sum",
        # mpe2's state() is every agent's observation, concatenated: the same vector, built
        # without observing every agent a second time.
        global_state="concat",
        clip_actions=continuous,
    )
    check_options(task, "default", obs_mode, obsk)
    return with_episode_length(task, episode_length)
