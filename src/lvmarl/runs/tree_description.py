"""A pytree's structure as plain data (JSON), and back, without running anything the data names.

``describe(treedef)`` writes a leaf as ``"*"`` and a node as ``{"type": "module:QualName",
"data": ..., "children": [...]}``, where ``data`` is the node's auxiliary data (a dict's keys,
a dataclass's static fields) made of None, booleans, numbers, strings, and ``{"tuple": [...]}``
or ``{"list": [...]}``. ``rebuild(description)`` returns the ``PyTreeDef``.

A description names node types, so ``rebuild`` resolves them under rules that let a crafted
description choose nothing but a container: the type must be a class of a module that is
already imported (nothing is imported, so no module's code runs), found by its qualified name;
it must be a tuple, list, dict or None, a named tuple with as many fields as children, or a
node type already registered with JAX. A structure that cannot be written this way (a type
defined inside a function, auxiliary data of another kind) raises ``Undescribable``.
"""

from __future__ import annotations

import sys
from typing import Any

import jax
from jax.tree_util import PyTreeDef, default_registry

LEAF = "*"
# Python's own containers go by short names (``NoneType`` is no attribute of ``builtins``).
_BUILTINS: dict[str, type] = {"tuple": tuple, "list": list, "dict": dict, "None": type(None)}


class Undescribable(ValueError):
    """A structure that plain data cannot express (or a description that is not one)."""


def _type_name(cls: type) -> str:
    for name, builtin in _BUILTINS.items():
        if cls is builtin:
            return name
    name = f"{cls.__module__}:{cls.__qualname__}"
    if _resolve(name) is not cls:
        raise Undescribable(f"type {name} cannot be found by its name")
    return name


def _resolve(name: str) -> type:
    if name in _BUILTINS:
        return _BUILTINS[name]
    module_name, _, qualname = name.partition(":")
    if not qualname or "<" in qualname:  # "<locals>": defined inside a function
        raise Undescribable(f"type {name!r} cannot be found by its name")
    module = sys.modules.get(module_name)
    if module is None:
        raise Undescribable(f"module {module_name!r} is not imported")
    found: Any = module
    for part in qualname.split("."):
        found = module.__dict__.get(part) if found is module else getattr(found, part, None)
        if found is None:
            raise Undescribable(f"type {name!r} does not exist")
    if not isinstance(found, type):
        raise Undescribable(f"{name!r} is not a type")
    return found


def _encode(value: Any) -> Any:
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, tuple | list):
        return {type(value).__name__: [_encode(item) for item in value]}
    raise Undescribable(f"auxiliary data of type {type(value).__name__}")


def _decode(value: Any) -> Any:
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, dict) and len(value) == 1:
        ((kind, items),) = value.items()
        if kind in ("tuple", "list") and isinstance(items, list):
            decoded = [_decode(item) for item in items]
            return tuple(decoded) if kind == "tuple" else decoded
    raise Undescribable(f"not auxiliary data: {value!r}")


def _distinct_keys(keys: list[Any], count: int) -> bool:
    try:
        return len(keys) == count and len(set(keys)) == count
    except TypeError:  # an unhashable key
        return False


def _is_namedtuple(cls: type) -> bool:
    return issubclass(cls, tuple) and isinstance(getattr(cls, "_fields", None), tuple)


def describe(treedef: PyTreeDef) -> Any:
    """``treedef`` as plain data (see the module docstring); raises ``Undescribable``."""
    node = treedef.node_data()
    if node is None:
        return LEAF
    cls, data = node
    return {
        "type": _type_name(cls),
        "data": _encode(data),
        "children": [describe(child) for child in treedef.children()],
    }


def rebuild(description: Any) -> PyTreeDef:
    """The ``PyTreeDef`` that ``describe`` wrote as ``description``; raises ``Undescribable``
    for anything else."""
    if description == LEAF:
        return jax.tree.structure(0)
    if not isinstance(description, dict) or set(description) != {"type", "data", "children"}:
        raise Undescribable("not a tree description")
    if not isinstance(description["children"], list):
        raise Undescribable("a node's children must be a list")
    cls = _resolve(description["type"])
    data = _decode(description["data"])
    children = [rebuild(child) for child in description["children"]]
    count = len(children)
    if cls in _BUILTINS.values():
        if cls is dict:
            ok = isinstance(data, list) and _distinct_keys(data, count)
        else:
            ok = data is None and (cls is not type(None) or count == 0)
    elif _is_namedtuple(cls):
        ok = data is None and count == len(cls._fields)
    else:
        ok = True  # a registered node type: the registry refuses any other
    if not ok:
        raise Undescribable(f"{description['type']} cannot have these children or data")
    try:
        return PyTreeDef.from_node_data_and_children(default_registry, (cls, data), children)
    except (RuntimeError, TypeError, ValueError) as error:
        raise Undescribable(f"{description['type']}: {error}") from None
