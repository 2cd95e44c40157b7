"""Epochs of shuffled minibatches, shared by the actor and critic updates, and the shuffle
itself (``permutation``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# jax.random.permutation's number of sorting rounds for n items: ceil(3 ln n / ln(2^32 − 1))
_ROUNDS_EXPONENT = 3
_KEY_BITS = 32


def _sort_rounds(n: int) -> int:
    return int(np.ceil(_ROUNDS_EXPONENT * np.log(max(1, n)) / np.log(np.iinfo(np.uint32).max)))


def _stable_order(keys: jax.Array) -> jax.Array:
    """The indices that sort uint32 ``keys`` [n] stably (equal keys keep their order), by
    least-significant-digit passes: each pass packs one digit of the key above the item's
    current position into one 32-bit integer and sorts those integers alone.

    XLA's CPU backend sorts a single integer array several times faster than keys with values
    (which go through a compiled comparator per comparison); the order is the same as
    ``lax.sort_key_val``'s stable one, since the packed integers are distinct and order the
    items by (digit, earlier passes' order)."""
    n = keys.shape[0]
    position_bits = max(1, math.ceil(math.log2(n)))
    digit_bits = _KEY_BITS - position_bits
    order = jnp.arange(n, dtype=jnp.uint32)
    for low in range(0, _KEY_BITS, digit_bits):
        width = min(digit_bits, _KEY_BITS - low)
        digit = (keys[order] >> low) & jnp.uint32((1 << width) - 1)
        packed = (digit << position_bits) | jnp.arange(n, dtype=jnp.uint32)
        # the sign bit flipped: int32 order is then uint32 order
        signed = jax.lax.bitcast_convert_type(packed ^ jnp.uint32(1 << 31), jnp.int32)
        ranked = jax.lax.bitcast_convert_type(jax.lax.sort(signed), jnp.uint32)
        order = order[(ranked ^ jnp.uint32(1 << 31)) & jnp.uint32((1 << position_bits) - 1)]
    return order.astype(jnp.int32)


def permutation(key: jax.Array, n: int) -> jax.Array:
    """``jax.random.permutation(key, n)``, the same permutation [n] (int32), computed faster
    on a CPU.

    jax sorts ``0..n−1`` by fresh random 32-bit keys, stably, in a few rounds; this draws the
    same keys and sorts by them with ``_stable_order``. Above 2^16 items (fewer bits left for
    the digits, more passes) jax's own function is used.
    """
    if n > 1 << 16:
        return jax.random.permutation(key, n)
    items = jnp.arange(n, dtype=jnp.int32)
    for _ in range(_sort_rounds(n)):
        key, subkey = jax.random.split(key)
        items = items[_stable_order(jax.random.bits(subkey, (n,), jnp.uint32))]
    return items


def epoch_orders(
    key: jax.Array | None, epochs: int, batch_size: int, num_minibatches: int
) -> jax.Array | None:
    """The samples' order in each of ``epochs`` epochs [epochs, B] (int32): the ``permutation``
    of each key of ``jax.random.split(key, epochs)``. None with one minibatch: the order of
    samples cannot matter, so the batch is used as it is (a gather costs more than the matmuls
    on CPU). The orders depend on the key alone, so they can be drawn before the samples
    exist, on another thread (``training/overlap.py``)."""
    if num_minibatches == 1:
        return None
    return jax.lax.map(lambda k: permutation(k, batch_size), jax.random.split(key, epochs))


def set_orders(
    key: jax.Array | None, sets: int, epochs: int, batch_size: int, num_minibatches: int
) -> jax.Array | None:
    """``epoch_orders`` of each of ``sets`` sets of samples [sets, epochs, B] (an agent's, a
    critic's), from the keys of ``jax.random.split(key, sets)``; None with one minibatch."""
    if num_minibatches == 1:
        return None
    return jax.lax.map(
        lambda k: epoch_orders(k, epochs, batch_size, num_minibatches),
        jax.random.split(key, sets),
    )


def run_epochs(
    update: Callable[[Any, Any], tuple[Any, Any]],
    carry: Any,
    data: Any,
    key: jax.Array | None,
    epochs: int,
    num_minibatches: int,
    orders: jax.Array | None = None,
) -> tuple[Any, Any]:
    """Apply ``update(carry, minibatch) -> (carry, metrics)`` over ``epochs`` passes.

    data: a pytree of arrays with a leading sample axis [B, ...]. Each epoch reshuffles the
    samples into ``num_minibatches`` equal minibatches, in the epoch's order of ``orders``
    [epochs, B] (drawn from ``key`` by ``epoch_orders`` when not given). With one minibatch
    the batch is used as it is. Returns the final carry and the metrics stacked
    [epochs, num_minibatches, ...].
    """
    batch_size = jax.tree.leaves(data)[0].shape[0]
    if orders is None:
        orders = epoch_orders(key, epochs, batch_size, num_minibatches)

    def one_epoch(carry, order):
        if order is None:
            minibatches = jax.tree.map(lambda x: x[None], data)
        else:
            minibatches = jax.tree.map(
                lambda x: x[order].reshape((num_minibatches, -1) + x.shape[1:]), data
            )
        return jax.lax.scan(update, carry, minibatches)

    return jax.lax.scan(one_epoch, carry, orders, length=epochs)
