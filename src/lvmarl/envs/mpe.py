"""The MPE tasks of the paper, through jaxmarl (docs/algorithms.md, "MPE conventions"): 25-step
episodes ended by truncation, the team reward is the sum of all agents' rewards, the critic sees
every agent's observation."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.envs.jaxmarl_adapter import ArrayStep, JaxMarlTask
from lvmarl.envs.jaxmarl_imports import package_inits_deferred
from lvmarl.envs.options import check_no_obs_options

with package_inits_deferred():
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT, DISCRETE_ACT
    from jaxmarl.environments.mpe.simple_reference import SimpleReferenceMPE
    from jaxmarl.environments.mpe.simple_speaker_listener import SimpleSpeakerListenerMPE
    from jaxmarl.environments.mpe.simple_spread import SimpleSpreadMPE

MPE_EPISODE_LENGTH = 25


class SpreadArrays:
    """jaxmarl's simple_spread (any number of agents and landmarks) reset and stepped on stacked
    arrays (an ``ArrayEnv``), with the values of its dictionary API.

    jaxmarl builds each agent's observation and reward on its own, so the compiled step has a
    piece per agent and grows with N; here each is one expression over all agents. The physics
    are jaxmarl's own (its environment forces and integration). ``tests/test_adapter.py`` checks
    the result against jaxmarl's dictionaries: the states, rewards and episode ends bit for bit,
    the observations to float rounding (XLA may fuse the position update into them differently).

    Without action or communication noise (simple_spread's default: both levels zero) a step
    draws no random numbers: jaxmarl adds zero times a normal draw to every force and message,
    which changes nothing but the sign of a zero, and costs a small draw in every step.
    """

    def __init__(self, env: SimpleSpreadMPE):
        self.env = env
        self.discrete = hasattr(env.action_space(env.agents[0]), "n")  # a Discrete space
        n = env.num_agents
        # others[i]: the other agents in index order, as each agent observes them
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32)
        self.noiseless = not (np.any(np.asarray(env.u_noise)) or np.any(np.asarray(env.c_noise)))

    def observations(self, state: Any) -> jax.Array:
        """[N, 4 + 2L + 4(N - 1)]: velocity, position, the landmarks and the other agents
        relative to the agent, the other agents' communication."""
        n = self.env.num_agents
        agents = state.p_pos[:n]
        landmarks = state.p_pos[None, n:] - agents[:, None]  # [N, L, 2]
        others = agents[self._others] - agents[:, None]  # [N, N - 1, 2]
        comm = state.c[:n][self._others]  # [N, N - 1, C]
        return jnp.concatenate(
            [
                state.p_vel[:n],
                agents,
                landmarks.reshape(n, -1),
                others.reshape(n, -1),
                comm.reshape(n, -1),
            ],
            axis=1,
        )

    def rewards(self, state: Any) -> jax.Array:
        """[N]: each agent's collisions (local) and the landmarks' coverage (global), mixed by
        ``local_ratio``."""
        env = self.env
        agents = env.agent_range
        collisions = jax.vmap(lambda a: jax.vmap(lambda b: env.is_collision(a, b, state))(agents))(
            agents
        )
        local = -1 * jnp.sum(collisions, axis=1)
        distances = jax.vmap(
            lambda landmark: (
                -1 * jnp.min(jnp.linalg.norm(state.p_pos[: env.num_agents] - landmark, axis=1))
            )
        )(state.p_pos[env.num_agents :])
        coverage = jnp.sum(distances)
        return local * env.local_ratio + coverage * (1 - env.local_ratio)

    def _world_step(self, state: Any, u: jax.Array) -> tuple[jax.Array, jax.Array]:
        """jaxmarl's ``_world_step`` without its noise draws: positions and velocities [N + L, 2]
        after the agents' forces u [N, 2]."""
        env = self.env
        forces = jnp.where(env.moveable[: env.num_agents, None], u, 0.0)
        forces = jnp.concatenate([forces, jnp.zeros((env.num_landmarks, 2))])
        forces = env._apply_environment_force(forces, state)
        return env._integrate_state(
            forces, state.p_pos, state.p_vel, env.mass, env.moveable, env.max_speed
        )

    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        _, state = self.env.reset(key)
        return state, self.observations(state)

    def step(self, key: jax.Array, env_state: Any, actions: jax.Array) -> ArrayStep:
        """actions [N, A]: 5 continuous values per agent, or a discrete index in column 0."""
        env = self.env
        if self.discrete:
            actions = actions[:, :1].astype(jnp.int32)
        u, c = env.action_decoder(env.agent_range, actions)
        c = jnp.asarray(c)
        if c.shape[1] < env.dim_c:  # silent agents' channels, kept as zeros
            c = jnp.concatenate([c, jnp.zeros((env.num_agents, env.dim_c - c.shape[1]))], axis=1)
        if self.noiseless:
            p_pos, p_vel = self._world_step(env_state, u)
            c = jnp.where(env.silent[:, None], 0.0, c)
        else:
            key, key_world = jax.random.split(key)
            p_pos, p_vel = env._world_step(key_world, env_state, u)
            c = env._apply_comm_action(
                jax.random.split(key, env.num_agents), c, env.c_noise, env.silent
            )
        done = env_state.step >= env.max_steps
        state = env_state.replace(p_pos=p_pos, p_vel=p_vel, c=c, done=done, step=env_state.step + 1)
        return ArrayStep(self.observations(state), state, self.rewards(state), done)


_SCENARIOS = {
    "simple_spread": SimpleSpreadMPE,
    "simple_reference": SimpleReferenceMPE,
    "simple_speaker_listener": SimpleSpeakerListenerMPE,
}


def make_mpe(
    scenario: str,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
    *,
    num_agents: int | None = None,
):
    """An MPE scenario as a ``Task``; ``action_space`` is "continuous" (the default) or
    "discrete". ``num_agents`` (simple_spread only, for the scaling benchmark): N agents and N
    landmarks instead of jaxmarl's 3, in a task named ``mpe/simple_spread_N``."""
    check_no_obs_options(f"mpe/{scenario}", obs_mode, obsk)
    if action_space == "default":
        action_space = "continuous"
    length = episode_length or MPE_EPISODE_LENGTH
    name, size = f"mpe/{scenario}", {}
    if num_agents is not None:
        if scenario != "simple_spread":
            raise ValueError(f"num_agents is for simple_spread only, not {scenario!r}")
        name, size = f"{name}_{num_agents}", dict(num_agents=num_agents, num_landmarks=num_agents)
    env = _SCENARIOS[scenario](
        action_type=CONTINUOUS_ACT if action_space == "continuous" else DISCRETE_ACT,
        # The adapter owns the time limit; the env's own limit must never come first.
        max_steps=length + 1,
        **size,
    )
    return JaxMarlTask(
        name,
        env,
        length,
        discrete=action_space == "discrete",
        arrays=SpreadArrays(env) if scenario == "simple_spread" else None,
    )


SCENARIOS = tuple(_SCENARIOS)
