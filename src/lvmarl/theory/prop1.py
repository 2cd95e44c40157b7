"""Proposition 1: the sampling-ratio explosion of the sequential (HAPPO-style) update.

The game has one state and 2N agents with actions {0, 1}; every agent receives +1 when at least
N agents play 1 (the event E) and -1 otherwise. Starting from the uniform joint policy, agents
m = 1..2N are updated in turn, each maximising the single-sample penalised surrogate of the
appendix proof,

    L^m(p) = p / pi(a^m) * W_m * A(a) - C * KL(pi^m || p),      W_m = R^{1:m-1}(a)  (raw)
                                                                 W_m = min(R^{1:m-1}(a), 1)  (clip)

on a joint action a in E. Setting dL/dp = 0 and multiplying by pi p (1 - p) gives the quadratic

    -w p^2 + (w - C pi) p + C pi^2 = 0,     w = W_m * A(a),

whose left side is C pi^2 > 0 at p = 0 and -C pi (1 - pi) < 0 at p = 1, so exactly one root lies
in (0, 1); L^m is strictly concave there, so that root is the maximiser.

Which joint action a in E, and what the other action gets: a policy over {0, 1} is one number, so
agent m's new policy gives p_m to its sampled action a^m and 1 - p_m to the other one. The proof
needs the ratio of every agent to be at least 3/2 on the sampled joint action; a product policy can
do this on one joint action only (each agent raises one of its two actions), never on all of E at
once. We take that joint action to be all ones, the member of E every agent's update pushes
towards: each agent raises action 1. Under the uniform old policy the law of R^{1:m-1}(a) and
E[(R A)^2] = E_{new}[R] do not depend on which action each agent raised, and raising action 1
everywhere makes |E[R A]| largest, so it gives the smallest variance of all 2^{2N} such choices:
the reported variance growth is the mildest one the construction allows.

The proof takes V = 0 and A = +-1 (``advantage="proof"``). With 2N agents the tie (exactly N ones)
belongs to E, so P(E) = 1/2 + C(2N, N) / 2^{2N+1} > 1/2 and the exact advantage of the uniform
policy is r - V with V = 2 P(E) - 1; ``advantage="centered"`` uses that one instead.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np

Advantage = Literal["proof", "centered"]

OLD_PROBABILITY = 0.5
EXACT_MAX_AGENTS = 16
CHUNK = 65536


class Prop1Result(NamedTuple):
    """Per-position quantities of the construction; every array has shape [2N], index m - 1.

    ``ratio`` is R^{1:m-1} on the sampled joint action (all ones); ``expected_ratio`` is the lower
    bound P(E) * R^{1:m-1} of E_{new}[R^{1:m-1}] that the proof derives from it and ``bound`` the
    paper's 1.5^{m-1} / 2. ``expected_ratio_product`` is E_{new}[R^{1:m-1}] of the product policy
    computed exactly. ``*_clipped`` repeat the construction with the weight min(R, 1) in the
    objective; there the clipped weight itself replaces R in the expectation. ``variance`` and
    ``variance_clipped`` are Monte Carlo estimates of Var_{a ~ uniform}[R A] and
    Var[min(R, 1) A], each with its own construction's new policies; ``variance_exact`` and
    ``variance_clipped_exact`` enumerate all 2^{2N} joint actions (None above 16 agents).
    """

    agents: int
    C: float
    advantage: Advantage
    samples: int
    seed: int
    p_event: float
    value: float
    advantage_on_event: float
    position: np.ndarray
    bound: np.ndarray
    updated_probability: np.ndarray
    ratio: np.ndarray
    expected_ratio: np.ndarray
    expected_ratio_product: np.ndarray
    updated_probability_clipped: np.ndarray
    weight_clipped: np.ndarray
    expected_ratio_clipped: np.ndarray
    expected_ratio_product_clipped: np.ndarray
    variance: np.ndarray
    variance_clipped: np.ndarray
    variance_exact: np.ndarray | None
    variance_clipped_exact: np.ndarray | None


class Construction(NamedTuple):
    """One sequential pass, arrays [2N]: new probabilities of actions 1 and 0, R^{1:m-1} at 1s."""

    probability: np.ndarray
    complement: np.ndarray
    ratio: np.ndarray


def surrogate_maximiser(w: np.ndarray | float, old: np.ndarray | float, C: float) -> np.ndarray:
    """argmax_p of p / old * w - C KL(old || p) over p in (0, 1), elementwise.

    w: weighted advantage R * A of the sampled action, any shape; old: its old probability,
    broadcastable to w. Returns the root in (0, 1) of -w p^2 + (w - C old) p + C old^2: for
    w > 0 the other root is negative, for w < 0 it exceeds 1, so the larger root is taken when
    w > 0 and the smaller when w < 0. A root within rounding of 1 comes back as 1.0; see
    `surrogate_update` for the complementary probability at full precision.
    """
    w, old = np.broadcast_arrays(np.asarray(w, dtype=np.float64), np.asarray(old, np.float64))
    c = C * old
    # w p^2 + b p + c0 = 0 with b = c - w, c0 = -c old; the roots are q / w and c0 / q with
    # q = -(b + sign(b) sqrt(disc)), a form that never subtracts nearly equal numbers.
    b = c - w
    c0 = -c * old
    disc = np.maximum(b * b - 4.0 * w * c0, 0.0)
    q = -0.5 * (b + np.where(b >= 0.0, 1.0, -1.0) * np.sqrt(disc))
    with np.errstate(divide="ignore", invalid="ignore"):
        root_a = q / w
        root_b = c0 / q
    pick = np.where(w > 0.0, np.fmax(root_a, root_b), np.fmin(root_a, root_b))
    # w = 0 leaves only the KL term, maximised at the old probability.
    return np.where(w == 0.0, old, pick)


def surrogate_update(w: float, old: float, C: float) -> tuple[float, float]:
    """New probabilities (sampled action, other action) of a two-action policy, both accurate.

    The other action's probability u = 1 - p maximises the same surrogate written in u, which
    is `surrogate_maximiser` with weight -w (1 - old) / old and old probability 1 - old, so a p
    that rounds to 1 still has a positive, correctly rounded complement.
    """
    p = float(surrogate_maximiser(w, old, C))
    u = float(surrogate_maximiser(-w * (1.0 - old) / old, 1.0 - old, C))
    return p, u


def event_probability(agents: int) -> float:
    """P(at least N of 2N uniform agents play 1) = 1/2 + C(2N, N) / 2^{2N+1}."""
    half = agents // 2
    return 0.5 + math.comb(agents, half) / 2.0 ** (agents + 1)


def sequential_update(agents: int, C: float, advantage_on_event: float, clip: bool) -> Construction:
    """The proof's pass over agents 1..2N on the sampled joint action (all ones, A > 0).

    Returns per position m the maximiser p_m of L^m, 1 - p_m, and
    R^{1:m-1} = prod_{k<m} p_k / (1/2).
    """
    probability, complement, ratio = np.empty(agents), np.empty(agents), np.empty(agents)
    running = 1.0
    for m in range(agents):
        ratio[m] = running
        weight = min(running, 1.0) if clip else running
        probability[m], complement[m] = surrogate_update(
            weight * advantage_on_event, OLD_PROBABILITY, C
        )
        running *= probability[m] / OLD_PROBABILITY
    return Construction(probability, complement, ratio)


def _weights(
    actions: np.ndarray, policy: Construction, advantage: np.ndarray, clip: bool
) -> np.ndarray:
    """actions [B, 2N] in {0, 1}; policy: the new policies; advantage [2] for (not E, E).

    Returns [B, 2N]: column m - 1 holds R^{1:m-1}(a) A(a), or min(R^{1:m-1}(a), 1) A(a).
    """
    agents = actions.shape[1]
    factor = np.where(actions == 1, policy.probability, policy.complement) / OLD_PROBABILITY
    ratio = np.ones(actions.shape)
    ratio[:, 1:] = np.cumprod(factor[:, :-1], axis=1)
    if clip:
        ratio = np.minimum(ratio, 1.0)
    in_event = actions.sum(axis=1) >= agents // 2
    return ratio * advantage[in_event.astype(np.int64)][:, None]


def _monte_carlo_variance(
    agents: int, samples: int, seed: int, policy: Construction, advantage, clip: bool
) -> np.ndarray:
    """Sample variance (ddof=1) over `samples` uniform joint actions, merged chunk by chunk.

    The raw and clipped estimates reuse `seed`, so they see the same joint actions.
    """
    rng = np.random.default_rng(seed)
    count, mean, m2 = 0, np.zeros(agents), np.zeros(agents)
    for start in range(0, samples, CHUNK):
        size = min(CHUNK, samples - start)
        x = _weights(rng.integers(0, 2, size=(size, agents)), policy, advantage, clip)
        chunk_mean = x.mean(axis=0)
        chunk_m2 = ((x - chunk_mean) ** 2).sum(axis=0)
        total = count + size
        delta = chunk_mean - mean
        mean = mean + delta * size / total
        m2 = m2 + chunk_m2 + delta**2 * count * size / total
        count = total
    return m2 / (count - 1)


def _exact_variance(agents: int, policy: Construction, advantage, clip: bool) -> np.ndarray:
    """Var under the uniform old policy by enumerating all 2^{2N} joint actions."""
    codes = np.arange(2**agents)[:, None]
    actions = (codes >> np.arange(agents)[None, :]) & 1
    return _weights(actions, policy, advantage, clip).var(axis=0)


def _expected_ratio_product(policy: Construction) -> np.ndarray:
    """E_{a ~ new}[R^{1:m-1}(a)] = prod_{k<m} (p_k^2 + (1 - p_k)^2) / (1/2), shape [2N]."""
    factor = (policy.probability**2 + policy.complement**2) / OLD_PROBABILITY
    return np.concatenate([[1.0], np.cumprod(factor[:-1])])


def proposition1(
    agents: int,
    C: float = 1.5,
    samples: int = 100_000,
    seed: int = 0,
    advantage: Advantage = "proof",
) -> Prop1Result:
    """Run the construction of Proposition 1 for 2N = `agents` and estimate the variances.

    agents: even, >= 2; C: KL penalty; samples: Monte Carlo joint actions (>= 2) drawn from the
    uniform old policy with `seed`; advantage: "proof" (A = +-1) or "centered" (A = r - V).
    """
    if agents < 2 or agents % 2:
        raise ValueError(f"agents must be an even integer >= 2, got {agents}")
    p_event = event_probability(agents)
    value = 2.0 * p_event - 1.0
    baseline = value if advantage == "centered" else 0.0
    adv = np.array([-1.0 - baseline, 1.0 - baseline])

    raw = sequential_update(agents, C, adv[1], clip=False)
    clipped = sequential_update(agents, C, adv[1], clip=True)
    weight_clipped = np.minimum(clipped.ratio, 1.0)
    exact = agents <= EXACT_MAX_AGENTS
    return Prop1Result(
        agents=agents,
        C=C,
        advantage=advantage,
        samples=samples,
        seed=seed,
        p_event=p_event,
        value=value,
        advantage_on_event=float(adv[1]),
        position=np.arange(1, agents + 1),
        bound=1.5 ** np.arange(agents) / 2.0,
        updated_probability=raw.probability,
        ratio=raw.ratio,
        expected_ratio=p_event * raw.ratio,
        expected_ratio_product=_expected_ratio_product(raw),
        updated_probability_clipped=clipped.probability,
        weight_clipped=weight_clipped,
        expected_ratio_clipped=p_event * weight_clipped,
        expected_ratio_product_clipped=_expected_ratio_product(clipped),
        variance=_monte_carlo_variance(agents, samples, seed, raw, adv, False),
        variance_clipped=_monte_carlo_variance(agents, samples, seed, clipped, adv, True),
        variance_exact=_exact_variance(agents, raw, adv, False) if exact else None,
        variance_clipped_exact=(_exact_variance(agents, clipped, adv, True) if exact else None),
    )
