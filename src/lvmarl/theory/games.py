"""Small fully cooperative Markov games as tables, with exact evaluation of product policies.

Shapes: S states, N agents, A actions per agent. A joint-action table carries one axis per agent,
so the reward is r[S, A, ..., A] and the transition P[S, A, ..., A, S']. A product policy is a
table pi[N, S, A] whose rows sum to one. Everything is float64 and solved exactly: values by the
linear Bellman system, best responses by policy iteration (finitely many policies, so it stops
at the exact optimum).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

IMPROVEMENT_TOL = 1e-12
MAX_JOINT_ACTIONS = 2**16


class TabularGame(NamedTuple):
    """A fully cooperative game: reward [S, A^N], transition [S, A^N, S], rho [S], gamma."""

    name: str
    reward: np.ndarray
    transition: np.ndarray
    rho: np.ndarray
    gamma: float

    @property
    def n_states(self) -> int:
        return self.reward.shape[0]

    @property
    def n_agents(self) -> int:
        return self.reward.ndim - 1

    @property
    def n_actions(self) -> int:
        return self.reward.shape[1]

    def checked(self) -> TabularGame:
        """Return the game after checking shapes and that P and rho are distributions."""
        S, N, A = self.n_states, self.n_agents, self.n_actions
        if self.reward.shape != (S,) + (A,) * N:
            raise ValueError(f"reward must have shape {(S,) + (A,) * N}, got {self.reward.shape}")
        if self.transition.shape != (S,) + (A,) * N + (S,):
            raise ValueError(f"transition must have shape {(S,) + (A,) * N + (S,)}")
        if self.rho.shape != (S,):
            raise ValueError(f"rho must have shape ({S},), got {self.rho.shape}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma}")
        for label, table in (("transition", self.transition), ("rho", self.rho)):
            if (table < 0).any() or not np.allclose(table.sum(axis=-1), 1.0):
                raise ValueError(f"{label} rows must be probability distributions")
        return self


class Evaluation(NamedTuple):
    """Exact values of a product policy: v [S], q [S, A^N], advantage q - v [S, A^N], J."""

    v: np.ndarray
    q: np.ndarray
    advantage: np.ndarray
    j: float


def _check_sizes(**sizes: int) -> None:
    for key, size in sizes.items():
        low = 1 if key == "states" else 2
        if size < low:
            raise ValueError(f"{key} must be an integer >= {low}, got {size}")


def _single_state(name: str, reward: np.ndarray) -> TabularGame:
    """A one-step (bandit) game: one state, gamma = 0, every joint action returns to it."""
    transition = np.ones(reward.shape + (1,))
    return TabularGame(name, reward[None].astype(np.float64), transition[None], np.ones(1), 0.0)


def majority(agents: int = 8) -> TabularGame:
    """Proposition 1's game: 2N = `agents` agents, actions {0, 1}; +1 if >= N play 1, else -1."""
    if agents < 2 or agents % 2:
        raise ValueError(f"agents must be an even integer >= 2, got {agents}")
    ones = np.indices((2,) * agents).sum(axis=0)
    return _single_state("majority", np.where(ones >= agents // 2, 1.0, -1.0)).checked()


CLIMBING = np.array([[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]])


def coordination(kind: str = "climbing", penalty: float = -10.0, agents: int = 2) -> TabularGame:
    """Two agents (`agents` must be 2), three actions, one step; rewards over their max |r|.

    "climbing" (Claus and Boutilier): optimum (0, 0) = 11, suboptimal equilibrium (1, 1) = 7.
    "penalty": 10 on (0, 0) and (2, 2), `penalty` (< 0) on (0, 2) and (2, 0), 2 on (1, 1), which
    is a suboptimal equilibrium.
    """
    if agents != 2:
        raise ValueError(f"agents must be 2 for the coordination game, got {agents}")
    if kind == "climbing":
        table = CLIMBING
    elif kind == "penalty":
        table = np.array([[10.0, 0.0, penalty], [0.0, 2.0, 0.0], [penalty, 0.0, 10.0]])
    else:
        raise ValueError(f"unknown coordination kind {kind!r}; valid choices: climbing, penalty")
    return _single_state(f"coordination-{kind}", table / np.abs(table).max()).checked()


def random_common_payoff(agents: int = 3, actions: int = 3, seed: int = 0) -> TabularGame:
    """One-step game with rewards drawn i.i.d. uniform on [-1, 1] from `seed`."""
    _check_sizes(agents=agents, actions=actions)
    rng = np.random.default_rng(seed)
    table = rng.uniform(-1.0, 1.0, (actions,) * agents)
    return _single_state("random_common_payoff", table).checked()


def markov(
    agents: int = 2, states: int = 3, actions: int = 2, gamma: float = 0.9, seed: int = 0
) -> TabularGame:
    """A random discounted Markov game: rewards uniform on [0, 1], rows of P ~ Dirichlet(1/2).

    rho is uniform. The Dirichlet(1/2) rows make transitions depend strongly on the joint action,
    so where the agents steer the chain matters, not just the immediate reward.
    """
    _check_sizes(agents=agents, states=states, actions=actions)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1), got {gamma}")
    rng = np.random.default_rng(seed)
    shape = (states,) + (actions,) * agents
    reward = rng.uniform(0.0, 1.0, shape)
    transition = rng.dirichlet(np.full(states, 0.5), size=shape)
    return TabularGame("markov", reward, transition, np.full(states, 1.0 / states), gamma).checked()


GAMES: dict[str, Callable[..., TabularGame]] = {
    "majority": majority,
    "coordination": coordination,
    "random_common_payoff": random_common_payoff,
    "markov": markov,
}


def make_game(name: str, **kwargs) -> TabularGame:
    """Build a registered game by name; kwargs go to its factory."""
    if name not in GAMES:
        raise ValueError(f"unknown game {name!r}; valid choices: {', '.join(GAMES)}")
    game = GAMES[name](**kwargs)
    joint = game.n_actions**game.n_agents
    if joint > MAX_JOINT_ACTIONS:
        raise ValueError(f"{name} has {joint} joint actions; at most {MAX_JOINT_ACTIONS} fit")
    return game


def uniform_policy(game: TabularGame) -> np.ndarray:
    """The uniform product policy, [N, S, A]."""
    A = game.n_actions
    return np.full((game.n_agents, game.n_states, A), 1.0 / A)


def joint_probability(pi: np.ndarray, agents: Sequence[int], log: bool = False) -> np.ndarray:
    """prod_{i in agents} pi[i, s, a_i]: pi [N, S, A] -> [S, A, ..., A] (one axis per agent).

    With log=True, pi holds log-probabilities and the result is the joint log-probability.
    """
    S = pi.shape[1]
    joint = np.zeros((S,)) if log else np.ones((S,))
    for i in agents:
        factor = pi[i].reshape((S,) + (1,) * (joint.ndim - 1) + (-1,))
        joint = joint[..., None] + factor if log else joint[..., None] * factor
    return joint


def marginalise(table: np.ndarray, pi: np.ndarray, keep: Sequence[int]) -> np.ndarray:
    """E over the agents not in `keep` of a joint-action table, others drawn from pi.

    table: [S, A^N, *rest] (one axis per agent after the state, then trailing axes such as S');
    pi: [N, S, A]. Returns [S, A^{len(keep)}, *rest] with the kept agents' axes in `keep`'s order,
    e.g. the partial Q^{1:m}(s, a^{1:m}) for keep = the first m agents of the update order.
    """
    N, S = pi.shape[0], pi.shape[1]
    out = table
    rest = table.ndim - 1 - N
    kept = [i for i in range(N) if i in keep]
    # Contract from the last agent down so the axis numbers of the agents still to go never move.
    for i in reversed(range(N)):
        if i in keep:
            continue
        shape = [S] + [1] * (out.ndim - 1)
        shape[1 + i] = pi.shape[2]
        out = (out * pi[i].reshape(shape)).sum(axis=1 + i)
    order = [kept.index(i) for i in keep]
    axes = [0] + [1 + k for k in order] + list(range(1 + len(kept), 1 + len(kept) + rest))
    return out.transpose(axes)


def evaluate(game: TabularGame, pi: np.ndarray) -> Evaluation:
    """Exact V, Q, advantage and J = rho . V of the product policy pi [N, S, A]."""
    S = game.n_states
    joint = joint_probability(pi, range(game.n_agents)).reshape(S, -1)
    reward = game.reward.reshape(S, -1)
    transition = game.transition.reshape(S, -1, S)
    r_pi = (joint * reward).sum(axis=1)
    p_pi = np.einsum("sa,sat->st", joint, transition)
    v = np.linalg.solve(np.eye(S) - game.gamma * p_pi, r_pi)
    q = reward + game.gamma * transition @ v
    q = q.reshape(game.reward.shape)
    advantage = q - v.reshape((S,) + (1,) * game.n_agents)
    return Evaluation(v, q, advantage, float(game.rho @ v))


def solve_mdp(reward: np.ndarray, transition: np.ndarray, gamma: float) -> np.ndarray:
    """Optimal values [S] of an MDP with reward [S, A] and transition [S, A, S] by policy iteration.

    A state switches action only when that gains more than 1e-12, so ties cannot cycle and the
    loop ends at a policy whose values are optimal to solver precision.
    """
    S, A = reward.shape
    policy = reward.argmax(axis=1)
    states = np.arange(S)
    for _ in range(max(1, A**S) + 1):
        v = np.linalg.solve(np.eye(S) - gamma * transition[states, policy], reward[states, policy])
        q = reward + gamma * transition @ v
        best = q.argmax(axis=1)
        improve = q[states, best] > q[states, policy] + IMPROVEMENT_TOL
        if not improve.any():
            return v
        policy = np.where(improve, best, policy)
    raise RuntimeError("policy iteration did not terminate")


def optimal_return(game: TabularGame) -> float:
    """max over joint (not necessarily product) policies of J: the centralised MDP's optimum."""
    S = game.n_states
    reward = game.reward.reshape(S, -1)
    transition = game.transition.reshape(S, -1, S)
    return float(game.rho @ solve_mdp(reward, transition, game.gamma))


def best_response_value(game: TabularGame, pi: np.ndarray, agent: int) -> float:
    """max over pi_i' of J(pi_i', pi_-i): the MDP agent `agent` faces with the others fixed."""
    reward = marginalise(game.reward, pi, [agent])
    transition = marginalise(game.transition, pi, [agent])
    return float(game.rho @ solve_mdp(reward, transition, game.gamma))


def nash_gaps(game: TabularGame, pi: np.ndarray) -> np.ndarray:
    """Per-agent gains of a unilateral best response, [N]: max_pi_i' J(pi_i', pi_-i) - J(pi)."""
    j = evaluate(game, pi).j
    return np.array([best_response_value(game, pi, i) - j for i in range(game.n_agents)])


def nash_gap(game: TabularGame, pi: np.ndarray) -> float:
    """The NE gap max_i max_pi_i' J(pi_i', pi_-i) - J(pi) of the product policy pi [N, S, A]."""
    return float(nash_gaps(game, pi).max())


def deterministic_policy(game: TabularGame, actions: Sequence[int]) -> np.ndarray:
    """pi [N, S, A] in which agent i plays actions[i] in every state."""
    pi = np.zeros((game.n_agents, game.n_states, game.n_actions))
    for i, a in enumerate(actions):
        pi[i, :, a] = 1.0
    return pi


__all__ = [
    "GAMES",
    "Evaluation",
    "TabularGame",
    "best_response_value",
    "coordination",
    "deterministic_policy",
    "evaluate",
    "joint_probability",
    "majority",
    "make_game",
    "markov",
    "marginalise",
    "nash_gap",
    "nash_gaps",
    "optimal_return",
    "random_common_payoff",
    "solve_mdp",
    "uniform_policy",
]
