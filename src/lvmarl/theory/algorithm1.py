"""Algorithm 1 with exact quantities: sequential KL-regularised updates with the clipped weight.

At iteration k the agents are ordered (a fresh random permutation, or 0..N-1), and agent i_m,
m = 1..N, takes the closed-form step of the appendix update rule (eq. "updaterule"),

    pi_{k+1}^{i_m}(. | s)  ∝  pi_k^{i_m}(. | s) exp(g(s, .) / beta_k),
    g(s, a) = E_{b ~ pi_k^{1:m-1}} [ min(R^{1:m-1}(s, b), 1) Q^{1:m}_{pi_k}(s, b, a) ],

where b = a^{1:m-1} are the actions of the agents already updated in this iteration and
R^{1:m-1}(s, b) = prod_{j<m} pi_{k+1}^{i_j}(b_j|s) / pi_k^{i_j}(b_j|s) uses their new policies;
Q^{1:m}_{pi_k} is the joint Q of pi_k with the agents after position m averaged out under pi_k.
The expectation is a finite sum, computed exactly as sum_b min(pi_{k+1}, pi_k)(b|s) Q^{1:m}(s, b, a)
since pi_k R = pi_{k+1}; with weight="raw" the unclipped R gives sum_b pi_{k+1}(b|s) Q^{1:m}.
The update is applied in every state. beta_k = beta sqrt(K) for all k, so every K is its own run.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np

from lvmarl.theory.games import (
    TabularGame,
    evaluate,
    joint_probability,
    marginalise,
    nash_gap,
    uniform_policy,
)

Order = Literal["random", "fixed"]
Weight = Literal["clipped", "raw"]


class Step(NamedTuple):
    """One iteration's result: log_pi [N, S, A] of pi_{k+1} and the largest weight it used."""

    log_pi: np.ndarray
    max_weight: float


class Run(NamedTuple):
    """One run of K iterations; gaps [K + 1] holds the NE gap of pi_0..pi_K."""

    K: int
    gaps: np.ndarray
    nash_gap_mean: float
    nash_gap_last: float
    ret: float
    max_weight: float
    policy: np.ndarray


class Convergence(NamedTuple):
    """Runs for several K (arrays [len(K)]) and the least-squares slope of log gap_mean on log K."""

    K: np.ndarray
    nash_gap_mean: np.ndarray
    nash_gap_last: np.ndarray
    ret: np.ndarray
    max_weight: np.ndarray
    fitted_slope: float | None


def _log_softmax(x: np.ndarray) -> np.ndarray:
    shifted = x - x.max(axis=-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))


def sequential_step(
    game: TabularGame,
    log_pi: np.ndarray,
    order: Sequence[int],
    step_size: float,
    weight: Weight = "clipped",
) -> Step:
    """One iteration of Algorithm 1 from pi_k = exp(log_pi) [N, S, A], agents in `order`.

    step_size is beta_k^{-1}. Policies are kept as logarithms so that probabilities far below
    float64's smallest normal number still carry their exponent through later ratios.
    """
    pi = np.exp(log_pi)
    q = evaluate(game, pi).q
    new_log_pi = log_pi.copy()
    largest = 0.0
    for m, agent in enumerate(order):
        previous = list(order[:m])
        q_partial = marginalise(q, pi, previous + [agent])
        log_old = joint_probability(log_pi, previous, log=True)
        log_new = joint_probability(new_log_pi, previous, log=True)
        if weight == "clipped":
            log_w = np.minimum(log_new - log_old, 0.0)
        else:
            log_w = log_new - log_old
        largest = max(largest, float(np.exp(log_w.max())))
        # pi_k * w is the measure the expectation integrates Q^{1:m} against.
        measure = np.exp(log_old + log_w)
        axes = tuple(range(1, 1 + m))
        g = (measure[..., None] * q_partial).sum(axis=axes)
        new_log_pi[agent] = _log_softmax(log_pi[agent] + step_size * g)
    return Step(new_log_pi, largest)


def run(
    game: TabularGame,
    K: int,
    beta: float,
    order: Order = "random",
    weight: Weight = "clipped",
    seed: int = 0,
) -> Run:
    """K iterations of Algorithm 1 from the uniform policy with beta_k = beta sqrt(K).

    nash_gap_mean averages the NE gap over pi_0..pi_{K-1}: Algorithm 1 returns one of them drawn
    uniformly, so this is its expected gap. nash_gap_last and ret are the gap and J of pi_K.
    """
    rng = np.random.default_rng(seed)
    step_size = 1.0 / (beta * np.sqrt(K))
    log_pi = np.log(uniform_policy(game))
    gaps = np.empty(K + 1)
    largest = 0.0
    for k in range(K):
        gaps[k] = nash_gap(game, np.exp(log_pi))
        agents = rng.permutation(game.n_agents) if order == "random" else range(game.n_agents)
        log_pi, step_weight = sequential_step(game, log_pi, list(agents), step_size, weight)
        largest = max(largest, step_weight)
    policy = np.exp(log_pi)
    gaps[K] = nash_gap(game, policy)
    return Run(
        K=K,
        gaps=gaps,
        nash_gap_mean=float(gaps[:K].mean()),
        nash_gap_last=float(gaps[K]),
        ret=evaluate(game, policy).j,
        max_weight=largest,
        policy=policy,
    )


def fitted_slope(K: Sequence[int], gap: Sequence[float]) -> float | None:
    """Least-squares slope of log gap on log K; None with fewer than two distinct K."""
    x, y = np.log(np.asarray(K, dtype=np.float64)), np.log(np.asarray(gap, dtype=np.float64))
    if np.unique(x).size < 2:
        return None
    return float(np.polyfit(x, y, 1)[0])


def convergence(
    game: TabularGame,
    K: Sequence[int],
    beta: float,
    order: Order = "random",
    weight: Weight = "clipped",
    seed: int = 0,
) -> Convergence:
    """One run per entry of K, each with its own beta_k = beta sqrt(K) and the same seed."""
    runs = [run(game, k, beta, order, weight, seed) for k in K]
    gap_mean = np.array([r.nash_gap_mean for r in runs])
    return Convergence(
        K=np.asarray(K),
        nash_gap_mean=gap_mean,
        nash_gap_last=np.array([r.nash_gap_last for r in runs]),
        ret=np.array([r.ret for r in runs]),
        max_weight=np.array([r.max_weight for r in runs]),
        fitted_slope=fitted_slope(K, gap_mean),
    )
