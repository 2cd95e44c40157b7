"""A sweep's grid: the values each key takes, their cartesian product, and the run names.

Pure functions of the given values; the typed training configuration is checked elsewhere
(``lvmarl.sweep.plan``). A string value is read as on the command line: for a scalar key a
comma list is several values (``algo=happo,clip_happo``); for a tuple-valued key (``hidden``,
``weight_clip``) each bracketed group is one value (``hidden=[64,64],[128,128]``) and a bare
comma list is a single value (``hidden=64,64``). A YAML list is several values, except that for
a tuple-valued key a flat list is one value and a list of lists is several.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from lvmarl.config.engine import ConfigError

# The characters a run name keeps; anything else becomes "-" (a "/" of an env name included).
_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+-]")
# Longer names are cut and made unique with a digest (file names stop at 255 bytes).
MAX_NAME = 150
# The name of the only run of a sweep in which no key takes more than one value.
SINGLE_RUN = "run"


def _brackets(key: str, text: str) -> list[str]:
    """``"[64,64],[128,128]"`` -> ``["64,64", "128,128"]``; anything else between or around the
    groups than commas and spaces is an error."""
    groups = re.findall(r"\[([^\[\]]*)\]", text)
    rest = re.sub(r"\[[^\[\]]*\]", "", text)
    if not groups or rest.replace(",", "").strip():
        raise ConfigError(
            f"{key} takes bracketed values to sweep, such as {key}=[64,64],[128,128]; got {text!r}"
        )
    return groups


def _natural(text: str) -> Any:
    """A command-line item as YAML would hold it: a number when it reads as one (``"64"`` ->
    64), the string otherwise. Booleans stay strings: ``off`` is also a folder name."""
    for kind in (int, float):
        try:
            value = kind(text)
        except ValueError:
            continue
        return value if math.isfinite(value) else text
    return text


def _items(text: str) -> list[Any]:
    return [_natural(item.strip()) for item in text.replace("(", "").replace(")", "").split(",")]


def split_values(key: str, raw: Any, is_tuple: bool) -> list[Any]:
    """The values ``key`` takes in the grid, from a command-line string or a YAML value. A
    value of a tuple-valued key is a list of its items; a command-line item that reads as a
    number becomes one (``hidden=[64,64],[128,128]`` -> ``[[64, 64], [128, 128]]``)."""
    if isinstance(raw, str):
        text = raw.strip()
        if is_tuple:
            return [_items(group) for group in (_brackets(key, text) if "[" in text else [text])]
        values = [item.strip() for item in text.split(",")]
        if len(values) > 1 and not all(values):
            raise ConfigError(f"{key} has an empty value in {raw!r}")
        return [_natural(value) for value in values]
    if isinstance(raw, list | tuple):
        if not raw:
            raise ConfigError(f"{key} has an empty list of values")
        if is_tuple and not any(isinstance(item, list | tuple) for item in raw):
            return [list(raw)]
        return [list(item) if isinstance(item, list | tuple) else item for item in raw]
    return [raw]


def cli_token(value: Any) -> str:
    """A grid value as ``lvmarl train`` reads it back: ``[64, 64]`` -> ``64,64``, ``True`` ->
    ``true``, ``None`` -> ``none``."""
    if isinstance(value, list | tuple):
        return ",".join(cli_token(item) for item in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    return repr(value) if isinstance(value, float) else str(value)


def expand(axes: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """The cartesian product of ``axes`` (key -> its values), in the order the keys and values
    are given: ``{"a": [1, 2], "b": [3]}`` -> ``[{"a": 1, "b": 3}, {"a": 2, "b": 3}]``."""
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes.values())]


def format_value(value: Any) -> str:
    """A typed value as it appears in a run name: ``(64, 64)`` -> ``64x64``, ``True`` ->
    ``true``, ``None`` -> ``none``, a float by its shortest repr."""
    if isinstance(value, list | tuple):
        return "x".join(format_value(item) for item in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    return str(value)


def run_name(keys: Mapping[str, Any]) -> str:
    """The folder name of a run: its swept keys (typed values), sorted, as ``key=value`` joined
    by commas, filesystem-safe: ``{"env": "mpe/simple_spread", "algo": "happo"}`` ->
    ``algo=happo,env=mpe-simple_spread``."""
    if not keys:
        return SINGLE_RUN
    name = ",".join(f"{k}={format_value(keys[k])}" for k in sorted(keys))
    name = _UNSAFE.sub("-", name)
    if len(name) > MAX_NAME:
        digest = hashlib.sha256(name.encode()).hexdigest()[:10]
        name = f"{name[: MAX_NAME - 11]}-{digest}"
    return name
