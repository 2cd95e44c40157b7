"""SMAX, jaxmarl's JAX re-implementation of StarCraft micromanagement, as ``smax/<map>`` tasks:
the stand-in for the paper's SMAC experiments (docs/environments.md, "SMAX").

- The agents are the allied units; the enemies follow jaxmarl's heuristic policy (attack the
  closest unit in range, otherwise advance), as in jaxmarl's ``HeuristicEnemySMAX``.
- Actions: Discrete(5 + enemies): four moves, stop, then one attack per enemy. The action mask
  is jaxmarl's ``get_avail_actions``: an attack only on a live enemy in range; a dead agent may
  only stop.
- A dead agent's observation is all zeros and its active mask 0 (alive at the step it acts);
  it still receives the team reward.
- Team reward: the one reward every ally receives (not their sum): the enemies' health lost
  this step as a fraction of their total, plus 1 for a win. An episode's return is thus at most
  2, a tenth of SMAC's normalized 20 (ValueNorm and advantage normalization make the learner
  insensitive to the scale).
- Episodes end at a battle's end (termination) or at 100 steps (a truncation, owned by the
  adapter: the environment's own limit is pushed past it).
- Outcomes: a win is a battle's end with every enemy dead and an ally alive (exactly the steps
  where the reward includes the bonus of 1); the dead fraction is that of the allies.
- Global state (EP): jaxmarl's world state, for every unit (allies, then enemies) its health
  fraction, position, weapon cooldown and unit-type one-hot (zeros once dead), then every unit's
  team and type. Positions and cooldowns are raw (map units and seconds), not normalized: the
  critic relies on its input normalization (``feature_norm``, the reference's feature
  normalization).
- Agent-specific state (FP): the world state, the agent's one-hot id and its own features from
  its observation (health, position scaled by the map size, cooldown scaled by its maximum,
  unit type): ``agent_state_features`` (see ``base.agent_states``).

Maps: every scenario jaxmarl registers (``jaxmarl.environments.smax.MAP_NAME_TO_SCENARIO``),
plus ``8m_vs_9m`` (8 against 9 marines, exactly SMAC's composition) and ``2M7m_vs_3M8m``:
MMM2's marauders and marines without its medivacs, *not* the SC2 map MMM2. Two of the paper's
maps cannot be expressed (``UNAVAILABLE``): MMM2 (SMAX has no medivacs and no healing) and
corridor (SMAX has no terrain). Positions follow SMAX's own layout (two groups facing each
other on a 32×32 map), not the SC2 maps' geometry.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lvmarl.envs.jaxmarl_adapter import JaxMarlTask
from lvmarl.envs.jaxmarl_imports import package_inits_deferred
from lvmarl.envs.options import check_no_obs_options

with package_inits_deferred():
    from jaxmarl.environments.smax import HeuristicEnemySMAX, Scenario
    from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

SMAX_EPISODE_LENGTH = 100

# SMAX unit types: 0 marine, 1 marauder, 2 stalker, 3 zealot, 4 zergling, 5 hydralisk.
_MARINE, _MARAUDER = 0, 1

EXTRA_MAPS: dict[str, Scenario] = {
    "8m_vs_9m": Scenario(jnp.zeros((17,), jnp.uint8), 8, 9, False, False),
    # MMM2 is 1 medivac, 2 marauders, 7 marines against 1 medivac, 3 marauders, 8 marines.
    "2M7m_vs_3M8m": Scenario(
        jnp.array([_MARAUDER] * 2 + [_MARINE] * 7 + [_MARAUDER] * 3 + [_MARINE] * 8, jnp.uint8),
        9,
        11,
        False,
        False,
    ),
}

UNAVAILABLE: dict[str, str] = {
    "MMM2": (
        "smax/MMM2 cannot be expressed in SMAX: it has no medivacs and no healing; stand-ins: "
        "smax/2M7m_vs_3M8m (MMM2's marauders and marines without the medivacs, not the SC2 map) "
        "or smax/3s5z_vs_3s6z (another heterogeneous super-hard map)"
    ),
    "corridor": (
        "smax/corridor cannot be expressed in SMAX: it has no terrain, and corridor is its "
        "choke point; stand-ins: smax/3s_vs_5z (a few units that must kite a stronger force) "
        "or smax/6h_vs_8z (a super-hard map against melee units)"
    ),
}


def maps() -> tuple[str, ...]:
    """The names of every expressible map, jaxmarl's and ours."""
    return tuple(sorted({*MAP_NAME_TO_SCENARIO, *EXTRA_MAPS}))


def scenario(map_name: str) -> Scenario:
    if map_name in UNAVAILABLE:
        raise ValueError(UNAVAILABLE[map_name])
    if map_name in EXTRA_MAPS:
        return EXTRA_MAPS[map_name]
    if map_name in MAP_NAME_TO_SCENARIO:
        return MAP_NAME_TO_SCENARIO[map_name]
    raise ValueError(f"unknown SMAX map {map_name!r}; valid choices: {', '.join(maps())}")


def make_smax(
    map_name: str,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
) -> JaxMarlTask:
    """The map ``map_name`` as a ``Task`` (discrete actions only, one observation layout)."""
    check_no_obs_options(f"smax/{map_name}", obs_mode, obsk)
    if action_space not in ("default", "discrete"):
        raise ValueError(
            f"action_space {action_space!r} is not available on smax/{map_name}; "
            "valid choices: default, discrete"
        )
    length = episode_length or SMAX_EPISODE_LENGTH
    env = HeuristicEnemySMAX(scenario=scenario(map_name), max_steps=length + 1)
    num_allies = env.num_allies
    own_features = len(env.own_features)
    obs_dim = int(env.observation_space(env.agents[0]).shape[0])

    def alive(state) -> jax.Array:
        return state.state.unit_alive[:num_allies]

    def outcome(state) -> tuple[jax.Array, jax.Array]:
        allies = state.state.unit_alive[:num_allies]
        enemies = state.state.unit_alive[num_allies:]
        won = allies.any() & ~enemies.any()
        return won.astype(jnp.float32), (~allies).astype(jnp.float32).mean()

    return JaxMarlTask(
        f"smax/{map_name}",
        env,
        length,
        discrete=True,
        global_state_fn=lambda state, _obs: env.get_world_state(state),
        team_reward="shared",
        active_fn=alive,
        outcome_fn=outcome,
        # The agent's own features close its observation (jaxmarl's unit-list layout).
        agent_state_features=tuple(range(obs_dim - own_features, obs_dim)),
    )
