"""How a trajectory [T, E, K, ...] (K agents or value channels) becomes the networks' training
samples: single steps for MLP networks (``StepSamples``), chunks of consecutive steps of one
environment for recurrent ones (``ChunkSamples``, docs/algorithms.md, "Recurrent policies").
Both have the same methods: the learner picks one at construction and lays out the actors' and
the critics' training data with it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from lvmarl.algorithms.types import Chunks


def item_major(x: jax.Array) -> jax.Array:
    """[T, E, K, ...] -> [K, T*E, ...]: one row of samples per agent (or per critic)."""
    x = jnp.moveaxis(x, 2, 0)
    return x.reshape((x.shape[0], -1) + x.shape[3:])


def chunk_major(x: jax.Array, length: int) -> jax.Array:
    """[T, E, K, ...] -> [K, (T/L)·E, L, ...]: each item's chunks of L consecutive steps of one
    environment, chunk-major (all environments' first chunks, then their second ...)."""
    x = x.reshape((x.shape[0] // length, length) + x.shape[1:])  # [T/L, L, E, K, ...]
    x = jnp.moveaxis(jnp.moveaxis(x, 3, 0), 2, 3)  # [K, T/L, E, L, ...]
    return x.reshape((x.shape[0], -1) + x.shape[3:])


def step_major(x: jax.Array, steps: int) -> jax.Array:
    """The inverse of ``chunk_major``: [K, (T/L)·E, L, ...] -> [T, E, K, ...]."""
    items, _, length = x.shape[:3]
    x = x.reshape((items, steps // length, -1) + x.shape[2:])  # [K, T/L, E, L, ...]
    x = jnp.moveaxis(x, 3, 2)  # [K, T/L, L, E, ...]
    x = x.reshape((items, steps) + x.shape[3:])  # [K, T, E, ...]
    return jnp.moveaxis(x, 0, 2)


class StepSamples:
    """MLP networks: a training sample is one step, a network's input one observation."""

    # the leading shape of the example input that ``init`` traces a network with
    init_lead: tuple[int, ...] = ()

    def memory(self) -> tuple[jax.Array, ...]:
        """A network's extra inputs next to the example input of ``init``: none."""
        return ()

    def items(self, x: jax.Array) -> jax.Array:
        """[T, E, K, ...] -> [K, T·E, ...]: each item's (agent's or value channel's) samples."""
        return item_major(x)

    def inputs(self, x: jax.Array, hidden: Any, start: Any) -> jax.Array:
        """Network inputs x [T, E, K, D] -> [K, T·E, D]; hidden and start are not used."""
        return item_major(x)


class ChunkSamples:
    """Recurrent networks: a training sample is a chunk of ``length`` consecutive steps of one
    environment, a network's input ``Chunks`` that start from the hidden state the rollout had."""

    init_lead: tuple[int, ...] = (1,)  # a sequence of one step

    def __init__(self, length: int, hidden_size: int):
        self.length = length
        self.hidden_size = hidden_size

    def memory(self) -> tuple[jax.Array, ...]:
        """The extra inputs of one step from the zero state: hidden [H] and start flags [1]."""
        return jnp.zeros((self.hidden_size,), jnp.float32), jnp.ones((1,), jnp.float32)

    def items(self, x: jax.Array) -> jax.Array:
        """[T, E, K, ...] -> [K, (T/L)·E, L, ...]: each item's chunks (``chunk_major``)."""
        return chunk_major(x, self.length)

    def inputs(self, x: jax.Array, hidden: jax.Array, start: jax.Array) -> Chunks:
        """Network inputs x [T, E, K, D], hidden [T, E, K, H] (before each step) and start
        [T, E] -> ``Chunks`` with leading [K, (T/L)·E], each with the state before its first
        step."""
        start = jnp.broadcast_to(start[:, :, None], x.shape[:3]).astype(jnp.float32)
        return Chunks(
            inputs=self.items(x),
            hidden=self.items(hidden)[:, :, 0],
            start=self.items(start),
        )
