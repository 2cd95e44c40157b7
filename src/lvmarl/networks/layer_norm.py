"""LayerNorm with the exact two-pass variance (as torch computes it) and a hand-written
derivative: fewer passes over the activations than the autodiff of the forward, which matters
on CPU where these reductions cost as much as the matmuls."""

from __future__ import annotations

from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp


def _normalize(x, eps):
    mean = x.mean(-1, keepdims=True)
    centered = x - mean
    inv_std = jax.lax.rsqrt((centered * centered).mean(-1, keepdims=True) + eps)
    return centered * inv_std, inv_std


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    """x: [..., D]; scale, bias: [D]. Normalizes over the last axis."""
    return _normalize(x, eps)[0] * scale + bias


@layer_norm.defjvp
def _layer_norm_jvp(eps, primals, tangents):
    # A tangent rule that is linear in a few whole-array ops; reverse mode transposes it, so
    # forward and reverse mode (and TRPO's forward-over-reverse products) all stay cheap.
    x, scale, bias = primals
    dx, dscale, dbias = tangents
    normalized, inv_std = _normalize(x, eps)
    dnormalized = inv_std * (
        dx - dx.mean(-1, keepdims=True) - normalized * (dx * normalized).mean(-1, keepdims=True)
    )
    out = normalized * scale + bias
    return out, dnormalized * scale + normalized * dscale + dbias


class LayerNorm(nn.Module):
    """Affine LayerNorm over the last axis; parameters ``scale`` and ``bias`` like flax's."""

    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        features = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        return layer_norm(x, scale, bias, self.epsilon)
