"""The search space of ``lvmarl tune``: the training keys a trial draws, and what from.

An entry names a training key, or several joined by ``+`` that always take one value together
(``ppo_epochs+critic_epochs``: the actor's and the critic's epochs). It draws from a list of
choices (categorical) or from a range, ``low:high`` or ``low:high:log``, of floats or integers
by the key's type; keys that are not numbers (booleans, names, tuples) take choices only. On the
command line a comma list is choices (for a tuple-valued key, bracketed groups:
``hidden=[64,64],[128,128]``), as in ``lvmarl sweep``; in a YAML file a list is choices and a
range is a mapping ``{low: 1e-4, high: 1e-3, log: true}`` or a quoted ``"1e-4:1e-3:log"``.

The named spaces are the searches behind the paper's presets (``NAMED_SPACES``).
"""

from __future__ import annotations

import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from lvmarl.config.engine import ConfigError, coerce
from lvmarl.sweep.grid import cli_token, split_values

# A range: two numbers and an optional ":log", nothing else (a folder name never matches).
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^\s*({_NUMBER})\s*:\s*({_NUMBER})\s*(?::\s*(log)\s*)?$")
TIE = "+"
# Keys a trial never draws: the seeds its score is the mean over.
NOT_SEARCHED = ("seed", "seeds")

Kind = Literal["categorical", "float", "int"]


@dataclass(frozen=True)
class Entry:
    """One dimension of the space. ``name`` is the Optuna parameter (the keys joined by ``+``);
    ``choices`` hold Optuna-ready values (a tuple-valued key's choices as their command-line
    text, ``"64,64"``); ``low``/``high``/``log`` bound a range."""

    name: str
    keys: tuple[str, ...]
    kind: Kind
    choices: tuple[Any, ...] = ()
    low: float = 0.0
    high: float = 0.0
    log: bool = False

    def distribution(self) -> Any:
        """The Optuna distribution of this entry."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "categorical":
            return CategoricalDistribution(list(self.choices))
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log)
        return FloatDistribution(self.low, self.high, log=self.log)

    def assign(self, value: Any) -> dict[str, Any]:
        """The training keys this entry sets when it draws ``value``."""
        return {key: value for key in self.keys}

    def bounds(self) -> tuple[Any, ...]:
        """The values that stand for the whole entry in the checks: every choice, or both ends."""
        if self.kind == "categorical":
            return self.choices
        if self.kind == "int":
            return (int(self.low), int(self.high))
        return (self.low, self.high)

    def text(self) -> str:
        """``clip+value_clip=0.05,0.1`` or ``lr=0.0001:0.001:log``, as the command line has it."""
        if self.kind == "categorical":
            if any("," in cli_token(c) for c in self.choices):
                values = ",".join(f"[{cli_token(c)}]" for c in self.choices)
            else:
                values = ",".join(cli_token(c) for c in self.choices)
        else:
            low, high = self.bounds()
            values = f"{low}:{high}" + (":log" if self.log else "")
        return f"{self.name}={values}"

    def to_json(self) -> dict[str, Any]:
        """What identifies the entry in a study (a JSON mapping)."""
        if self.kind == "categorical":
            return {"name": self.name, "kind": self.kind, "choices": list(self.choices)}
        low, high = self.bounds()
        return {"name": self.name, "kind": self.kind, "low": low, "high": high, "log": self.log}


@dataclass(frozen=True)
class NamedSpace:
    """A search the paper's presets came from: its entries (command-line text) and the
    algorithms it is for (the trust region they share: ppo or trpo)."""

    name: str
    trust_region: str
    entries: tuple[str, ...]
    description: str


NAMED_SPACES: dict[str, NamedSpace] = {
    space.name: space
    for space in (
        NamedSpace(
            "paper/ppo",
            "ppo",
            (
                # the reference clips the value loss with the actor's ε
                "clip+value_clip=0.025,0.05,0.1,0.15,0.2",
                "ppo_epochs+critic_epochs=5,10,15",
                "entropy_coef=0,0.001,0.01",
                "lr_decay=false,true",
            ),
            "the PPO family (happo, clip_happo, mappo, ippo, coppo)",
        ),
        NamedSpace(
            "paper/trpo",
            "trpo",
            ("kl_threshold=0.001,0.005,0.01", "lr_decay=false,true"),
            "the TRPO family (hatrpo, clip_hatrpo)",
        ),
    )
}


def space_lines() -> list[str]:
    """What ``lvmarl tune list`` prints: each named space, its algorithms and its entries."""
    lines = []
    for space in NAMED_SPACES.values():
        lines.append(f"{space.name}: {space.description}")
        lines.extend(f"  {entry}" for entry in space.entries)
    return lines


def named_space(name: str, algo: str) -> dict[str, str]:
    """The entries of the named space ``name`` (key -> command-line value) for ``algo``; an
    unknown name, or a space of another algorithm family, is a ``ConfigError``."""
    from lvmarl.algorithms.registry import ALGORITHMS

    if name not in NAMED_SPACES:
        raise ConfigError(f"unknown space {name!r}; valid choices: {', '.join(NAMED_SPACES)}")
    space = NAMED_SPACES[name]
    family = ALGORITHMS[algo].trust_region if algo in ALGORITHMS else None
    if family is not None and family != space.trust_region:
        fitting = [s for s in NAMED_SPACES.values() if s.trust_region == family]
        hint = f"; for {algo} use space={fitting[0].name}" if fitting else ""
        raise ConfigError(
            f"space {name} is for {space.description}, not for algo {algo} (a {family} "
            f"algorithm){hint}"
        )
    return dict(entry.split("=", 1) for entry in space.entries)


def _train_hints() -> dict[str, Any]:
    from lvmarl.config.train import TrainConfig

    return typing.get_type_hints(TrainConfig)


def _scalar_type(hint: Any) -> Any:
    """``int | None`` -> ``int``; other hints unchanged."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and args:
        return args[0]
    return hint


def entry_keys(name: str, valid: Sequence[str]) -> tuple[str, ...]:
    """The training keys of an entry name (``a+b`` -> ``("a", "b")``), checked."""
    hints = _train_hints()
    keys = tuple(k.strip() for k in name.split(TIE))
    for key in keys:
        if key not in hints or key == "out":
            raise ConfigError(f"unknown key {key!r}; valid keys: {', '.join(sorted(valid))}")
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{name} names a key twice")
    types = {repr(hints[k]) for k in keys}
    if len(types) > 1:
        raise ConfigError(f"{name} ties keys of different types; tie keys of one type")
    return keys


def _check_searchable(keys: Sequence[str]) -> None:
    for key in keys:
        if key in NOT_SEARCHED:
            raise ConfigError(
                f"{key} is not searched: a trial's score is the mean over its seeds; give "
                f"{key}= one value"
            )


def _range(name: str, keys: tuple[str, ...], low: Any, high: Any, log: bool) -> Entry:
    _check_searchable(keys)
    hint = _scalar_type(_train_hints()[keys[0]])
    if hint not in (int, float):
        raise ConfigError(
            f"{name} takes choices, not a range (it is not a number); give a comma list"
        )
    try:
        low, high = float(low), float(high)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: a range's ends must be numbers, got {low!r}:{high!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
        raise ConfigError(f"{name}: a range needs low < high, got {low:g}:{high:g}")
    if log and low <= 0:
        raise ConfigError(f"{name}: a log range needs low > 0, got {low:g}")
    if hint is int:
        if not (low.is_integer() and high.is_integer()):
            raise ConfigError(f"{name} takes integers: got the range {low:g}:{high:g}")
        return Entry(name, keys, "int", low=int(low), high=int(high), log=log)
    return Entry(name, keys, "float", low=low, high=high, log=log)


def _choice(key: str, value: Any) -> Any:
    """A choice as Optuna holds it: typed as the key (``"false"`` -> ``False``, ``0`` -> ``0.0``
    for a float key), a tuple as its command-line text (``"64,64"``)."""
    from lvmarl.config.train import TrainConfig

    typed = coerce(TrainConfig, key, value)
    return cli_token(typed) if isinstance(typed, tuple) else typed


def parse_entry(name: str, raw: Any, valid: Sequence[str]) -> Entry | dict[str, Any]:
    """The entry ``name=raw`` describes, or for a single value the fixed keys it sets
    (``{key: value}``, a tuple-valued key's value as a list). ``raw`` is command-line text or a
    YAML value."""
    keys = entry_keys(name, valid)
    hint = _train_hints()[keys[0]]
    if isinstance(raw, Mapping):
        extra = sorted(set(raw) - {"low", "high", "log"})
        if extra or not {"low", "high"} <= set(raw):
            raise ConfigError(
                f"{name}: a range is a mapping of low, high and optionally log, got {dict(raw)}"
            )
        return _range(name, keys, raw["low"], raw["high"], bool(raw.get("log", False)))
    if isinstance(raw, str):
        match = _RANGE.match(raw)
        if match:
            return _range(name, keys, match.group(1), match.group(2), bool(match.group(3)))
    values = split_values(name, raw, typing.get_origin(hint) is tuple)
    if len(values) == 1:
        return {key: values[0] for key in keys}
    _check_searchable(keys)
    choices = tuple(_choice(keys[0], v) for v in values)
    if len(set(map(repr, choices))) != len(choices):
        raise ConfigError(f"{name} gives a choice twice: {raw}")
    return Entry(name, keys, "categorical", choices=choices)


def check_unique(entries: Sequence[Entry]) -> None:
    """No training key may be drawn by two entries."""
    seen: dict[str, str] = {}
    for entry in entries:
        for key in entry.keys:
            if key in seen:
                raise ConfigError(f"{key} is searched twice (by {seen[key]} and {entry.name})")
            seen[key] = entry.name
