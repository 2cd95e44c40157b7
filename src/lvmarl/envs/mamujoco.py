"""Multi-agent MuJoCo (MaMuJoCo) tasks as host tasks: ``mamujoco/<Task>-<conf>``.

A conf ``NxK`` splits one robot's actuators among N agents with K actuators each. The robots are
Gymnasium's maintained ``-v5`` models (the paper used ``-v2``, which no longer installs; see
docs/environments.md); ManySegmentSwimmer and ManySegmentAnt are Gymnasium-Robotics' generated
models on top of ``Swimmer-v5`` and ``Ant-v5``.

Two observation modes:

- ``"full"`` (the default): the paper's (the reference implementation's) fully observable mode.
  Agent i sees ``o_i = concat(s, onehot(i))`` standardized by its own mean and standard deviation
  across its elements, where ``s`` is the single-agent observation; the critic sees ``s``
  standardized the same way. Agent i controls the i-th contiguous slice of the single-agent
  action vector.
- ``"local"``: Gymnasium-Robotics' partially observable MaMuJoCo. Each agent sees its joints'
  ``obsk``-hop neighbourhood (sizes differ, so observations are zero-padded to the widest
  agent); the critic sees ``state()``, the single-agent observation. Agents control the
  actuators of their partition (Gymnasium-Robotics' own for the configurations it ships, the
  contiguous split of the actuators in index order for the others).

In both modes policy actions in [-1, 1] are mapped linearly onto the actuators' control ranges,
``low + (a + 1) / 2 * (high - low)``, without clipping (MuJoCo clips to the control range).
Every agent gets the single-agent reward; the time limit (``episode_length``, 1000 by default)
is a truncation, an unhealthy robot (Ant, Humanoid, Walker2d falling) a termination.

The mujoco extra (``pip install -e '.[mujoco]'``) is imported only when a task is built.
"""

from __future__ import annotations

import functools
import math
import os
import re
import shutil
import tempfile
import warnings
from typing import Any

import numpy as np

from lvmarl.config.presets import MAMUJOCO_TASKS
from lvmarl.envs.base import Observation
from lvmarl.envs.host import HostStep, HostTask, pad_observation
from lvmarl.envs.mujoco_frames import MujocoFrames

# The paper's nine tasks: the keys of the table of their settings in config/presets.py, plain
# data that imports nothing (so neither JAX nor a cycle). A fixed robot is built in these
# configurations only.
PAPER_TASKS = tuple(MAMUJOCO_TASKS)
# Generated many-segment robots accept any NxK (N agents of K segments each).
MANY_SEGMENT = ("ManySegmentSwimmer", "ManySegmentAnt")
# Actuators per segment of a many-segment robot.
_ACTUATORS_PER_SEGMENT = {"ManySegmentSwimmer": 1, "ManySegmentAnt": 4}
# Local-mode partitions Gymnasium-Robotics ships among the fixed-robot tasks; the other
# paper configurations get the contiguous split (``_contiguous_factorization``).
SHIPPED_LOCAL = ("Ant-4x2", "HalfCheetah-2x3", "HalfCheetah-6x1")
DEFAULT_EPISODE_LENGTH = 1000
OBS_MODES = ("default", "full", "local")
MODEL = "v5"
_EXTRA = "needs the mujoco extra: pip install -e '.[mujoco]'"


def _valid_names() -> str:
    families = ", ".join(f"{task}-<N>x<K>" for task in MANY_SEGMENT)
    return ", ".join(f"mamujoco/{t}" for t in PAPER_TASKS) + f", mamujoco/{{{families}}}"


def parse_spec(spec: str) -> tuple[str, int, int]:
    """``"Ant-4x2"`` (or ``"mamujoco/Ant-4x2"``) -> ("Ant", 4, 2); ValueError if unknown."""
    name = spec.removeprefix("mamujoco/")
    match = re.fullmatch(r"([A-Za-z0-9]+)-(\d+)x(\d+)", name)
    if match is not None:
        task, agents, per_agent = match.group(1), int(match.group(2)), int(match.group(3))
        if name in PAPER_TASKS:
            return task, agents, per_agent
        if task in MANY_SEGMENT and agents >= 1 and per_agent >= 1:
            # A swimmer needs at least two segments to have a tail.
            if task != "ManySegmentSwimmer" or agents * per_agent >= 2:
                return task, agents, per_agent
    raise ValueError(f"unknown env 'mamujoco/{name}'; valid choices: {_valid_names()}")


def _import_extra() -> None:
    try:
        import gymnasium  # noqa: F401
        import mujoco  # noqa: F401
    except ImportError as error:
        raise ValueError(f"the mamujoco tasks {_EXTRA}") from error


def _import_mamujoco() -> Any:
    try:
        from gymnasium_robotics.envs.multiagent_mujoco import mujoco_multi
    except ImportError as error:
        raise ValueError(f"the mamujoco tasks {_EXTRA}") from error
    return mujoco_multi


# Model-compiler notices of Gymnasium's own v5 files (HalfCheetah sets the deprecated
# 'settotalmass'): they say nothing about a run, so they are not repeated in every process.
_QUIET_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def _mujoco_warning(text: str) -> None:
    if not any(quiet in text for quiet in _QUIET_WARNINGS):
        warnings.warn(f"MuJoCo: {text.strip()}", RuntimeWarning, stacklevel=2)


def _route_mujoco_warnings() -> None:
    """MuJoCo's warnings become Python warnings (instead of stderr lines and a MUJOCO_LOG.TXT
    file in the working folder)."""
    import mujoco

    if mujoco.get_mju_user_warning() is not _mujoco_warning:
        mujoco.set_mju_user_warning(_mujoco_warning)


def _single_agent_env(task: str, segments: int, episode_length: int) -> Any:
    """The single-agent ``-v5`` environment with ``episode_length`` as its time limit."""
    import gymnasium

    _route_mujoco_warnings()
    if task not in MANY_SEGMENT:
        return gymnasium.make(f"{task}-v5", max_episode_steps=episode_length)
    _import_mamujoco()
    from gymnasium_robotics.envs.multiagent_mujoco import many_segment_ant, many_segment_swimmer

    module = {"ManySegmentSwimmer": many_segment_swimmer, "ManySegmentAnt": many_segment_ant}[task]
    base = {"ManySegmentSwimmer": "Swimmer-v5", "ManySegmentAnt": "Ant-v5"}[task]
    # The model file is generated into a private folder (never into the installed package, where
    # parallel workers would overwrite and remove each other's file) and read once by MuJoCo.
    folder = tempfile.mkdtemp(prefix="lvmarl-mamujoco-")
    try:
        path = os.path.join(folder, f"{task}_{segments}.xml")
        module.gen_asset(n_segs=segments, asset_path=path)
        return gymnasium.make(base, xml_file=path, max_episode_steps=episode_length)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _contiguous_factorization(task: str, agents: int, per_agent: int) -> dict[str, Any]:
    """Gymnasium-Robotics' joint graph of ``task`` with the actuators, in index order, split into
    ``agents`` contiguous groups of ``per_agent`` (the full mode's slices)."""
    from gymnasium_robotics.envs.multiagent_mujoco.obsk import get_parts_and_edges

    parts, edges, global_nodes = get_parts_and_edges(task, None)
    nodes = sorted(parts[0], key=lambda node: node.act_ids)
    if len(nodes) != agents * per_agent:
        raise ValueError(
            f"mamujoco/{task}-{agents}x{per_agent}: {task} has {len(nodes)} actuators, "
            f"not {agents} x {per_agent}"
        )
    partition = [tuple(nodes[i * per_agent : (i + 1) * per_agent]) for i in range(agents)]
    return {"partition": partition, "edges": edges, "globals": global_nodes}


def _check_cover(name: str, indices: list[tuple[int, ...]], num_actuators: int) -> None:
    flat = sorted(i for idx in indices for i in idx)
    if flat != list(range(num_actuators)):
        raise ValueError(
            f"{name}: the agents' actuators {indices} do not cover the {num_actuators} "
            "actuators exactly once"
        )


# Arrays of mjData that a step computes and an environment may read before the next step
# (Ant's reward reads the torso's xpos, Humanoid's the bodies' xipos, both from before the
# step); their sizes are fixed by the model. A step recomputes them all, so with the
# integration state they make a restored environment step exactly as the saved one.
DERIVED_FIELDS = (
    "xpos", "xquat", "xmat", "xipos", "ximat", "xanchor", "xaxis",
    "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat",
    "light_xpos", "light_xdir", "subtree_com", "cinert", "cdof", "cvel", "cdof_dot",
    "subtree_linvel", "subtree_angmom", "cacc", "cfrc_int", "cfrc_ext",
    "qfrc_actuator", "qfrc_bias", "qfrc_passive", "qfrc_constraint",
    "actuator_length", "actuator_velocity", "actuator_force", "qacc", "sensordata", "energy",
)  # fmt: skip


def _integration_state() -> Any:
    """MuJoCo's integration state: with it, a step computes what it computed before the state
    was saved (time, qpos, qvel, act, the solver's warm start, controls, applied forces, mocap
    and equality states)."""
    import mujoco

    return mujoco.mjtState.mjSTATE_INTEGRATION


def _time_limit(env: Any) -> Any:
    """The ``TimeLimit`` wrapper of a ``gymnasium.make`` environment (it counts the steps)."""
    import gymnasium

    while not isinstance(env, gymnasium.wrappers.TimeLimit):
        env = env.env
    return env


class MaMuJoCoEnv:
    """One MaMuJoCo environment (a ``HostEnv``); see the module docstring for the modes.

    frame_size: (width, height) of ``render()``'s frames, or None for an environment that is
    never filmed. It changes nothing else: a filmed environment is built, and steps, exactly
    as the others.
    """

    def __init__(
        self,
        task: str,
        agents: int,
        per_agent: int,
        obs_mode: str,
        obsk: int,
        episode_length: int,
        frame_size: tuple[int, int] | None = None,
    ):
        self.name = f"mamujoco/{task}-{agents}x{per_agent}"
        self.num_agents = agents
        self.local = obs_mode == "local"
        segments = agents * per_agent
        self._env = _single_agent_env(task, segments, episode_length)
        self._frame_size = frame_size
        self._frames: MujocoFrames | None = None
        space = self._env.action_space
        num_actuators = int(space.shape[0])
        self._low = np.asarray(space.low, np.float64)
        self._span = np.asarray(space.high, np.float64) - self._low
        if self.local:
            factorization = None
            if task not in MANY_SEGMENT and f"{task}-{agents}x{per_agent}" not in SHIPPED_LOCAL:
                factorization = _contiguous_factorization(task, agents, per_agent)
            self.factorization = "gymnasium-robotics" if factorization is None else "contiguous"
            mujoco_multi = _import_mamujoco()
            self._multi = mujoco_multi.MultiAgentMujocoEnv(
                task,
                f"{agents}x{per_agent}",
                agent_obsk=obsk,
                agent_factorization=factorization,
                gym_env=self._env,
            )
            self.agent_names = tuple(self._multi.possible_agents)
            self.action_indices = tuple(
                tuple(int(node.act_ids) for node in part)
                for part in self._multi.agent_action_partitions
            )
            self.agent_obs_dims = tuple(
                int(self._multi.observation_space(a).shape[0]) for a in self.agent_names
            )
            self.state_dim = int(self._env.observation_space.shape[0])
        else:
            self.factorization = "contiguous"
            size = per_agent * _ACTUATORS_PER_SEGMENT.get(task, 1)
            if agents * size != num_actuators:
                raise ValueError(
                    f"{self.name}: {task} has {num_actuators} actuators, not {agents} x {size}"
                )
            self.agent_names = tuple(f"agent_{i}" for i in range(agents))
            self.action_indices = tuple(
                tuple(range(i * size, (i + 1) * size)) for i in range(agents)
            )
            self.state_dim = int(self._env.observation_space.shape[0])
            self.agent_obs_dims = (self.state_dim + agents,) * agents
        if len(self.action_indices) != agents:
            raise ValueError(
                f"{self.name}: the factorization has {len(self.action_indices)} agents"
            )
        _check_cover(self.name, list(self.action_indices), num_actuators)
        self.obs_dim = max(self.agent_obs_dims)
        self.action_dim = max(len(idx) for idx in self.action_indices)
        mask = np.zeros((agents, self.action_dim), np.float32)
        for i, idx in enumerate(self.action_indices):
            mask[i, : len(idx)] = 1.0
        self.agent_action_mask = mask
        # Padded [N, A] actions -> actuators: actuator targets[j] takes actions[rows[j], cols[j]].
        self._rows = np.array([i for i, idx in enumerate(self.action_indices) for _ in idx])
        self._cols = np.array([c for idx in self.action_indices for c in range(len(idx))])
        self._targets = np.array([t for idx in self.action_indices for t in idx])
        self._eye = np.eye(agents)
        self._active = np.ones((agents,), np.float32)

    @property
    def single_agent_env(self) -> Any:
        """The Gymnasium environment underneath (for inspection; ``step`` it only through us)."""
        return self._env

    def reset(self, seed: int | None = None) -> Observation:
        seed = None if seed is None else int(seed)
        if self.local:
            obs, _ = self._multi.reset(seed=seed)
            return self._local_observation(obs)
        s, _ = self._env.reset(seed=seed)
        return self._full_observation(s)

    def step(self, actions: np.ndarray) -> HostStep:
        """actions: [N, A] in [-1, 1], padded; each agent's first |slice| columns are used."""
        actions = np.asarray(actions, np.float64)
        control = np.empty_like(self._low)
        control[self._targets] = actions[self._rows, self._cols]
        control = self._low + (control + 1.0) / 2.0 * self._span
        if self.local:
            local = {
                a: control[list(idx)]
                for a, idx in zip(self.agent_names, self.action_indices, strict=True)
            }
            obs, rewards, terms, truncs, _ = self._multi.step(local)
            first = self.agent_names[0]
            observation = self._local_observation(obs)
            reward, terminated, truncated = rewards[first], terms[first], truncs[first]
        else:
            s, reward, terminated, truncated, _ = self._env.step(control)
            observation = self._full_observation(s)
        terminated = bool(terminated)
        return HostStep(
            observation=observation,
            reward=float(reward),
            terminated=terminated,
            truncated=bool(truncated) and not terminated,
        )

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on (``set_state`` puts it back; ``envs/snapshot.py``
        saves it): MuJoCo's integration state (time, qpos, qvel, act, warm start, controls,
        applied forces...), the derived arrays listed in ``DERIVED_FIELDS``, the random
        generator's state and the time limit's step count."""
        import mujoco

        env, spec = self._env.unwrapped, _integration_state()
        physics = np.empty(mujoco.mj_stateSize(env.model, spec), np.float64)
        mujoco.mj_getState(env.model, env.data, physics, spec)
        return {
            "physics": physics,
            "derived": {name: getattr(env.data, name).copy() for name in DERIVED_FIELDS},
            "np_random": env.np_random.bit_generator.state,
            "elapsed_steps": _time_limit(self._env)._elapsed_steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from ``get_state``'s ``state`` (of an environment of the same task)."""
        import mujoco

        env = self._env.unwrapped
        mujoco.mj_setState(env.model, env.data, state["physics"], _integration_state())
        # no mj_forward: it would compute the derived arrays at the restored positions, while
        # after a step they hold the values of the step's last substep
        for name, value in state["derived"].items():
            getattr(env.data, name)[...] = value
        env.np_random.bit_generator.state = state["np_random"]
        _time_limit(self._env)._elapsed_steps = state["elapsed_steps"]

    def render(self) -> np.ndarray:
        """The current frame [H, W, 3] through a camera that follows the robot (an environment
        built with a ``frame_size``)."""
        if self._frame_size is None:
            raise ValueError(f"{self.name}: this environment was built without a frame_size")
        if self._frames is None:
            base = self._env.unwrapped
            self._frames = MujocoFrames(base.model, base.data, *self._frame_size)
        return self._frames.render()

    def close(self) -> None:
        if self._frames is not None:
            self._frames.close()
        self._env.close()

    def _full_observation(self, s: np.ndarray) -> Observation:
        s = np.asarray(s, np.float64).reshape(-1)
        d, n = s.size, self.num_agents
        total = s.sum()
        # concat(s, onehot(i)) holds the same values for every i, so one mean and one standard
        # deviation standardize them all.
        mean = (total + 1.0) / (d + n)
        dev = s - mean
        std = math.sqrt((dev @ dev + (1.0 - mean) ** 2 + (n - 1) * mean**2) / (d + n))
        obs = np.empty((n, d + n), np.float32)
        obs[:, :d] = dev / std
        obs[:, d:] = (self._eye - mean) / std
        state = s - total / d
        state /= math.sqrt(state @ state / d)
        return Observation(
            obs=obs,
            global_state=state.astype(np.float32),
            action_mask=self.agent_action_mask,
            active=self._active,
        )

    def _local_observation(self, obs: dict[str, np.ndarray]) -> Observation:
        return pad_observation(
            [obs[a] for a in self.agent_names],
            self._multi.state(),
            self.obs_dim,
            self.agent_action_mask,
        )


# The frames of ``lvmarl eval render=true``: (width, height).
FRAME_SIZE = (320, 240)


def _build_env(
    task: str,
    agents: int,
    per_agent: int,
    obs_mode: str,
    obsk: int,
    episode_length: int,
    frame_size: tuple[int, int] | None = None,
) -> MaMuJoCoEnv:
    return MaMuJoCoEnv(task, agents, per_agent, obs_mode, obsk, episode_length, frame_size)


def make_mamujoco(
    spec: str,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
) -> HostTask:
    """The host task ``mamujoco/<spec>``, e.g. ``make_mamujoco("HalfCheetah-2x3")``.

    action_space: "default" or "continuous" (the same). episode_length: the time limit (1000).
    obs_mode: "default" = "full" (the paper's) or "local" (Gymnasium-Robotics', ``obsk`` hops).
    """
    task, agents, per_agent = parse_spec(spec)
    name = f"mamujoco/{task}-{agents}x{per_agent}"
    if action_space not in ("default", "continuous"):
        raise ValueError(
            f"unknown action_space {action_space!r} for {name}; valid choices: default, continuous"
        )
    if obs_mode not in OBS_MODES:
        raise ValueError(
            f"unknown obs_mode {obs_mode!r} for {name}; valid choices: {', '.join(OBS_MODES)}"
        )
    mode = "full" if obs_mode == "default" else obs_mode
    if isinstance(obsk, bool) or not isinstance(obsk, int | np.integer) or obsk < 0:
        raise ValueError(f"obsk must be an integer >= 0, got {obsk!r}")
    length = DEFAULT_EPISODE_LENGTH if episode_length is None else int(episode_length)
    if length < 1:
        raise ValueError(f"episode_length must be >= 1, got {episode_length!r}")
    _import_extra()
    if mode == "local" or task in MANY_SEGMENT:
        _import_mamujoco()
    make_env = functools.partial(_build_env, task, agents, per_agent, mode, int(obsk), length)
    probe = make_env()
    try:
        indices = probe.action_indices
        contiguous = all(idx == tuple(range(idx[0], idx[0] + len(idx))) for idx in indices)
        info: dict[str, object] = {
            "model": MODEL,
            "obs_mode": mode,
            "obsk": int(obsk) if mode == "local" else None,
            "factorization": probe.factorization,
            "action_indices": indices,
            "action_slices": tuple((idx[0], idx[0] + len(idx)) for idx in indices)
            if contiguous
            else None,
            "paper_task": f"{task}-{agents}x{per_agent}" in PAPER_TASKS,
        }
        return HostTask(
            name=name,
            num_agents=agents,
            agent_names=probe.agent_names,
            obs_dim=probe.obs_dim,
            state_dim=probe.state_dim,
            action_dim=probe.action_dim,
            discrete=False,
            episode_length=length,
            agent_action_mask=probe.agent_action_mask,
            agent_obs_dims=probe.agent_obs_dims,
            make_env=make_env,
            info=info,
            make_render_env=functools.partial(make_env, frame_size=FRAME_SIZE),
        )
    finally:
        probe.close()
