"""The paper's theory made runnable: Proposition 1's ratio explosion and Algorithm 1 on tables."""

from lvmarl.theory.algorithm1 import Convergence, Run, convergence, fitted_slope, run
from lvmarl.theory.commands import ConvergeConfig, Prop1Config, run_converge, run_prop1
from lvmarl.theory.games import GAMES, TabularGame, make_game, nash_gap
from lvmarl.theory.prop1 import Prop1Result, proposition1

__all__ = [
    "GAMES",
    "ConvergeConfig",
    "Convergence",
    "Prop1Config",
    "Prop1Result",
    "Run",
    "TabularGame",
    "convergence",
    "fitted_slope",
    "make_game",
    "nash_gap",
    "proposition1",
    "run",
    "run_converge",
    "run_prop1",
]
