"""Mapping a function over a leading axis (seeds, agents, critics) inside a compiled program.

``vmap`` turns every matmul into a batched one. XLA's CPU backend runs those several times
slower than the same matmuls one after another, and a batch of one slower still; accelerators
prefer the batched form. So on a CPU the items are processed in a compiled loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax


def on_cpu() -> bool:
    """Whether JAX computes on a CPU (its default backend)."""
    return jax.default_backend() == "cpu"


def default_batch() -> int:
    """1 (one item at a time) on a CPU, 0 (all items at once) on accelerators."""
    return 1 if on_cpu() else 0


def map_leading(fn: Callable[..., Any], args: tuple, batch: int = 0) -> Any:
    """``fn`` applied to every item along the leading axis of ``args`` (a tuple of pytrees).

    batch: items processed side by side (``vmap``) per step of a compiled loop; 0 means all at
    once. An axis of size one is squeezed rather than vmapped.
    """
    items = jax.tree.leaves(args)[0].shape[0]
    if items == 1:
        out = fn(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: x[None], out)
    if batch == 0 or batch >= items:
        return jax.vmap(fn)(*args)
    return jax.lax.map(lambda a: fn(*a), args, batch_size=None if batch == 1 else batch)
