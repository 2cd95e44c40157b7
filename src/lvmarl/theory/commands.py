"""``lvmarl theory prop1`` and ``lvmarl theory converge``: configs, runs, JSON, figures, tables."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from lvmarl.theory import algorithm1
from lvmarl.theory.games import GAMES, MAX_JOINT_ACTIONS, make_game, optimal_return
from lvmarl.theory.prop1 import Advantage, proposition1

PROP1_MAX_AGENTS = 256

# Step-size constants that put K = 10..1000 in the regime where the iterate-averaged gap follows
# its 1/sqrt(K) law (slopes in docs/theory.md). The theorem's beta = eps sqrt(2N / log A) is far
# larger and leaves all of K <= 1000 in the transient, where the averaged gap barely moves.
DEFAULT_BETA: dict[str, float] = {
    "majority": 0.3,
    "coordination": 0.01,
    "random_common_payoff": 0.1,
    "markov": 0.3,
}


def _help(default: Any, text: str) -> Any:
    return dataclasses.field(default=default, metadata={"help": text})


def _integer(key: str, value: Any, low: int, high: int | None = None) -> None:
    """Raise ValueError unless value is an int (not a bool) in [low, high]."""
    valid = isinstance(value, int) and not isinstance(value, bool)
    if valid and value >= low and (high is None or value <= high):
        return
    span = f">= {low}" if high is None else f"in [{low}, {high}]"
    raise ValueError(f"{key} must be an integer {span}, got {value!r}")


def _positive(key: str, value: Any) -> None:
    """Raise ValueError unless value is a finite real number > 0."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and value > 0):
        raise ValueError(f"{key} must be a finite number > 0, got {value!r}")


def _choice(key: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"unknown {key} {value!r}; valid choices: {', '.join(choices)}")


def _out(value: Any) -> None:
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"out must be a non-empty directory path, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Prop1Config:
    """Proposition 1's construction on the 2N-agent majority game."""

    agents: int = _help(8, "number of agents 2N (even, 2..256)")
    C: float = _help(1.5, "KL penalty coefficient of the surrogate (> 0)")
    samples: int = _help(100_000, "Monte Carlo joint actions from the uniform policy (>= 2)")
    seed: int = _help(0, "seed of the Monte Carlo sample (>= 0)")
    advantage: Advantage = _help("proof", "proof: A = +-1 as in the paper; centered: A = r - V")
    out: str = _help("runs/theory/prop1", "output directory for prop1.json and prop1.png")

    def validate(self) -> None:
        """Raise ValueError naming the first bad key and its valid range or choices."""
        _integer("agents", self.agents, 2, PROP1_MAX_AGENTS)
        if self.agents % 2:
            raise ValueError(f"agents must be an even integer in [2, 256], got {self.agents}")
        _positive("C", self.C)
        _integer("samples", self.samples, 2)
        _integer("seed", self.seed, 0)
        _choice("advantage", self.advantage, get_args(Advantage))
        _out(self.out)


@dataclasses.dataclass(frozen=True)
class ConvergeConfig:
    """Algorithm 1 run exactly on a tabular game for several iteration counts K."""

    game: str = _help("coordination", "tabular game: " + ", ".join(GAMES))
    K: tuple[int, ...] = _help((10, 30, 100, 300, 1000), "iteration counts, one run each (>= 1)")
    beta: float | None = _help(None, "step constant, beta_k = beta sqrt(K) (> 0); none: per game")
    order: Literal["random", "fixed"] = _help("random", "agent order in each iteration")
    weight: Literal["clipped", "raw"] = _help("clipped", "min(R, 1) (Algorithm 1) or raw R")
    seed: int = _help(0, "seed of the random agent orders (>= 0)")
    agents: int | None = _help(None, "number of agents; none: the game's default")
    game_seed: int = _help(0, "seed of the random games' tables (>= 0)")
    out: str = _help("runs/theory/converge", "output directory for converge.json and converge.png")

    def validate(self) -> None:
        """Raise ValueError naming the first bad key and its valid range or choices."""
        _choice("game", self.game, tuple(GAMES))
        if not isinstance(self.K, tuple) or not self.K:
            raise ValueError(f"K must be a non-empty tuple of integers >= 1, got {self.K!r}")
        for k in self.K:
            _integer("K", k, 1)
        if self.beta is not None:
            _positive("beta", self.beta)
        _choice("order", self.order, ("random", "fixed"))
        _choice("weight", self.weight, ("clipped", "raw"))
        _integer("seed", self.seed, 0)
        _integer("game_seed", self.game_seed, 0)
        if self.agents is not None:
            actions = make_game(self.game).n_actions
            largest = int(math.log(MAX_JOINT_ACTIONS) / math.log(actions) + 1e-9)
            _integer("agents", self.agents, 2, largest)
            # The factories know their own rules (majority: even; coordination: exactly 2).
            make_game(self.game, **self.game_kwargs())
        _out(self.out)

    def game_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for the game's factory: agents and seed where it takes them."""
        accepted = inspect.signature(GAMES[self.game]).parameters
        kwargs: dict[str, Any] = {"seed": self.game_seed}
        if self.agents is not None:
            kwargs["agents"] = self.agents
        return {key: value for key, value in kwargs.items() if key in accepted}

    def resolved_beta(self) -> float:
        return self.beta if self.beta is not None else DEFAULT_BETA[self.game]


def _jsonable(value: Any) -> Any:
    """numpy arrays and scalars to lists and floats; NaN and infinities to None."""
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def _write_json(data: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


def _table(header: list[str], rows: list[list[Any]]) -> str:
    """Right-aligned text table; floats in 4 significant digits."""

    def cell(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.4g}"
        return str(value)

    cells = [header] + [[cell(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    return "\n".join(
        "  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells
    )


def run_prop1(cfg: Prop1Config) -> dict[str, Any]:
    """Compute Proposition 1's quantities, write OUT/prop1.json and OUT/prop1.png, print a table.

    Returns the JSON payload: per-position lists of length 2N plus scalars and the config.
    """
    cfg.validate()
    result = proposition1(cfg.agents, cfg.C, cfg.samples, cfg.seed, cfg.advantage)
    data = _jsonable(result._asdict())
    data["config"] = dataclasses.asdict(cfg)
    out = Path(cfg.out)
    _write_json(data, out / "prop1.json")

    from lvmarl.theory.plots import plot_prop1

    plot_prop1(data, out / "prop1.png")
    header = ["m", "p_m", "R(a)", "P(E)R", "bound", "E_new[R]", "Var[RA]", "p_clip", "P(E)minR"]
    header.append("Var[minR A]")
    rows = [
        [
            int(result.position[i]),
            float(result.updated_probability[i]),
            float(result.ratio[i]),
            float(result.expected_ratio[i]),
            float(result.bound[i]),
            float(result.expected_ratio_product[i]),
            float(result.variance[i]),
            float(result.updated_probability_clipped[i]),
            float(result.expected_ratio_clipped[i]),
            float(result.variance_clipped[i]),
        ]
        for i in range(cfg.agents)
    ]
    print(
        f"Proposition 1: 2N = {cfg.agents}, C = {cfg.C}, advantage = {cfg.advantage}, "
        f"P(E) = {result.p_event:.4f}, V = {result.value:.4f}, {cfg.samples} samples"
    )
    print(_table(header, rows))
    print(f"wrote {out / 'prop1.json'} and {out / 'prop1.png'}")
    return data


def run_converge(cfg: ConvergeConfig) -> dict[str, Any]:
    """Run Algorithm 1 for every K, write OUT/converge.json and OUT/converge.png, print a table.

    Returns the JSON payload: lists over K and the fitted slope of log gap_mean on log K.
    """
    cfg.validate()
    game = make_game(cfg.game, **cfg.game_kwargs())
    beta = cfg.resolved_beta()
    result = algorithm1.convergence(game, cfg.K, beta, cfg.order, cfg.weight, cfg.seed)
    data = _jsonable(
        {
            "K": list(cfg.K),
            "nash_gap_mean": result.nash_gap_mean,
            "nash_gap_last": result.nash_gap_last,
            "return": result.ret,
            "fitted_slope": result.fitted_slope,
            "max_weight": result.max_weight,
            "game": game.name,
            "agents": game.n_agents,
            "states": game.n_states,
            "actions": game.n_actions,
            "gamma": game.gamma,
            "beta": beta,
            "weight": cfg.weight,
            "optimal_return": optimal_return(game),
            "config": dataclasses.asdict(cfg),
        }
    )
    out = Path(cfg.out)
    _write_json(data, out / "converge.json")

    from lvmarl.theory.plots import plot_converge

    plot_converge(data, out / "converge.png")
    rows = [
        [int(k), float(mean), float(last), float(ret), float(weight)]
        for k, mean, last, ret, weight in zip(
            cfg.K,
            result.nash_gap_mean,
            result.nash_gap_last,
            result.ret,
            result.max_weight,
            strict=True,
        )
    ]
    print(
        f"Algorithm 1 on {game.name}: N = {game.n_agents}, S = {game.n_states}, "
        f"A = {game.n_actions}, gamma = {game.gamma}, beta = {beta}, order = {cfg.order}, "
        f"weight = {cfg.weight}, optimal J = {data['optimal_return']:.4g}"
    )
    print(_table(["K", "gap_mean", "gap_last", "J_last", "max_weight"], rows))
    slope = result.fitted_slope
    print("fitted slope of log gap_mean vs log K: " + ("-" if slope is None else f"{slope:.3f}"))
    print(f"wrote {out / 'converge.json'} and {out / 'converge.png'}")
    return data
