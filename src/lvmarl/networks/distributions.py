"""Action distributions: a diagonal Gaussian with a state-independent bounded std, and a
categorical whose unavailable actions are masked out.

Both are NamedTuples (pytrees), so they pass through ``vmap``/``scan`` and share one interface:
``log_prob``, ``entropy``, ``kl``, ``sample`` and ``mode``. Padded action dimensions (agents with
fewer action dimensions than the widest agent) are excluded through ``dim_mask``.

A sample is ``sample_with(noise(key))``: ``noise`` draws the random numbers a sample is made of
and reads only the distribution's shapes, so an abstract instance (from ``jax.eval_shape``)
draws them too. That lets a rollout draw every step's noise before its loop
(rollout/jax_rollout.py), with the same numbers as drawing them step by step.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

# Logit given to unavailable actions. Finite, so that differences of log-probabilities stay
# finite (−inf would give NaN in ratios and in the reference's KL approximation).
UNAVAILABLE_LOGIT = -1e10

# a Python float (weakly typed, so float32 in float32 arithmetic, the same value as
# jnp.log's): no JAX operation, and so no compilation, at import time
_LOG_2PI = math.log(2.0 * math.pi)


def flat_draw(draw, key: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    """``draw(key, shape, dtype)`` (``jax.random.normal``, ``gumbel``) made as one draw of
    ``prod(shape)`` numbers, reshaped to ``shape``. A draw's numbers follow the flattened index
    of its shape, so they are the same numbers; XLA's CPU backend compiles the draw of one
    dimension several times faster than a draw of several (it computes the counters from an
    index of every dimension), and a rollout draws the noise of all its steps at once. Where
    the draw is made in the program that samples with it, XLA fuses the two, and the flat
    draw's kernel can round the sample differently in its last bit: ``noise`` draws flat only
    when asked (``flat``)."""
    return draw(key, (math.prod(shape),), dtype).reshape(shape)


class Gaussian(NamedTuple):
    """Diagonal Gaussian over ``D`` (padded) action dimensions.

    mean: [..., D]; std: [..., D] (broadcastable); dim_mask: [..., D], 1 for real dimensions.
    """

    mean: jax.Array
    std: jax.Array
    dim_mask: jax.Array

    def log_prob_per_dim(self, action: jax.Array) -> jax.Array:
        """Log-density per dimension, zero on padded dimensions. action: [..., D] -> [..., D]."""
        z = (action - self.mean) / self.std
        logp = -0.5 * z**2 - jnp.log(self.std) - 0.5 * _LOG_2PI
        return logp * self.dim_mask

    def log_prob(self, action: jax.Array) -> jax.Array:
        """Joint log-density summed over real dimensions. action: [..., D] -> [...]."""
        return self.log_prob_per_dim(action).sum(-1)

    def entropy(self) -> jax.Array:
        """Entropy summed over real dimensions: [...]."""
        per_dim = 0.5 + 0.5 * _LOG_2PI + jnp.log(self.std)
        return (jnp.broadcast_to(per_dim, self.mean.shape) * self.dim_mask).sum(-1)

    def kl(self, other: Gaussian) -> jax.Array:
        """Exact KL(self ‖ other) summed over real dimensions: [...]."""
        var_ratio = (self.std / other.std) ** 2
        mean_term = ((self.mean - other.mean) / other.std) ** 2
        per_dim = 0.5 * (var_ratio + mean_term - 1.0 - jnp.log(var_ratio))
        return (per_dim * self.dim_mask).sum(-1)

    def noise(self, key: jax.Array, flat: bool = False) -> jax.Array:
        """Standard normal draws [..., D], one per dimension (``flat``: drawn by
        ``flat_draw``, the same numbers)."""
        draw = partial(flat_draw, jax.random.normal) if flat else jax.random.normal
        return draw(key, self.mean.shape, self.mean.dtype)

    def sample_with(self, noise: jax.Array) -> jax.Array:
        """The sample [..., D] made of ``noise``; padded dimensions are zero."""
        return (self.mean + self.std * noise) * self.dim_mask

    def sample(self, key: jax.Array) -> jax.Array:
        """A sample [..., D]; padded dimensions are zero."""
        return self.sample_with(self.noise(key))

    def mode(self) -> jax.Array:
        """The mean, used for deterministic evaluation: [..., D]."""
        return self.mean * self.dim_mask


class Categorical(NamedTuple):
    """Categorical over ``A`` (padded) actions; ``log_probs`` are normalized, with unavailable
    actions at ``UNAVAILABLE_LOGIT`` before normalization. log_probs: [..., A]."""

    log_probs: jax.Array

    @classmethod
    def from_logits(cls, logits: jax.Array, available: jax.Array) -> Categorical:
        """Replace the logits of unavailable actions (``available`` == 0) and normalize."""
        masked = jnp.where(available > 0, logits, UNAVAILABLE_LOGIT)
        return cls(jax.nn.log_softmax(masked, axis=-1))

    def log_prob(self, action: jax.Array) -> jax.Array:
        """action: [...] integer (or [..., 1]) -> [...]."""
        index = action.astype(jnp.int32)
        if index.ndim == self.log_probs.ndim:
            index = index[..., 0]
        return jnp.take_along_axis(self.log_probs, index[..., None], axis=-1)[..., 0]

    def probs(self) -> jax.Array:
        return jnp.exp(self.log_probs)

    def entropy(self) -> jax.Array:
        """Entropy [...]; unavailable actions contribute exactly zero."""
        return -(self.probs() * self.log_probs).sum(-1)

    def kl(self, other: Categorical) -> jax.Array:
        """The true KL(self ‖ other) [...]; docs/algorithms.md compares it with the reference's
        approximation used in TRPO."""
        return (self.probs() * (self.log_probs - other.log_probs)).sum(-1)

    def noise(self, key: jax.Array, flat: bool = False) -> jax.Array:
        """Gumbel draws [..., A], one per action: the sample is the action whose log-probability
        plus draw is largest, as ``jax.random.categorical`` samples (``flat``: drawn by
        ``flat_draw``, the same numbers)."""
        draw = partial(flat_draw, jax.random.gumbel) if flat else jax.random.gumbel
        return draw(key, self.log_probs.shape, self.log_probs.dtype)

    def sample_with(self, noise: jax.Array) -> jax.Array:
        """The sample made of ``noise``: action indices [..., 1] as float32, so that actions of
        both kinds share a buffer."""
        return jnp.argmax(noise + self.log_probs, axis=-1)[..., None].astype(jnp.float32)

    def sample(self, key: jax.Array) -> jax.Array:
        """Action indices [..., 1] as float32 (``sample_with``)."""
        return self.sample_with(self.noise(key))

    def mode(self) -> jax.Array:
        """The most probable action [..., 1]."""
        return jnp.argmax(self.log_probs, axis=-1)[..., None].astype(jnp.float32)
