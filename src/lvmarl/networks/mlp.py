"""Multi-layer perceptrons for actors and critics (docs/algorithms.md, "Networks").

Trunk: optional input LayerNorm, then per hidden layer Dense → ReLU → LayerNorm. Orthogonal
initialisation with the ReLU gain √2 and zero biases; actor heads use gain 0.01, the value head
gain 1. The Gaussian std is state-independent, ``σ = std_y_coef · sigmoid(θ / std_x_coef)`` with
θ initialised to 1, so σ starts at 0.366 and never exceeds 0.5.

With ``recurrent`` the trunk is followed by a GRU of the last hidden width and a LayerNorm, and the
head reads the GRU's output (docs/algorithms.md, "Recurrent policies"). A recurrent network takes
sequences: inputs [..., L, D], the hidden state before the first step [..., H] and the episode-start
flags [..., L]; the hidden state is zeroed before every step that starts an episode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.networks.distributions import Categorical, Gaussian
from lvmarl.networks.layer_norm import LayerNorm

# √2 rounded to float32, as the parameters use it; computed without a JAX operation, which
# would compile a program at import time
RELU_GAIN = float(np.float32(math.sqrt(2.0)))
LAYER_NORM_EPS = 1e-5


class MLP(nn.Module):
    """x: [..., D_in] -> features [..., hidden[-1]]."""

    hidden: Sequence[int]
    feature_norm: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.feature_norm:
            x = LayerNorm(epsilon=LAYER_NORM_EPS, name="feature_norm")(x)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(
                width,
                kernel_init=nn.initializers.orthogonal(RELU_GAIN),
                bias_init=nn.initializers.zeros,
                name=f"dense_{i}",
            )(x)
            x = nn.relu(x)
            x = LayerNorm(epsilon=LAYER_NORM_EPS, name=f"norm_{i}")(x)
        return x


class GRU(nn.Module):
    """A GRU over sequences: (x [..., L, D], hidden [..., H], start [..., L]) -> the hidden state
    after every step [..., L, H], with H = ``width``.

    Before step t the carried state is multiplied by (1 − start_t), so an episode that starts
    inside the sequence starts from the zero state, whatever came before it.
    """

    width: int

    @nn.compact
    def __call__(self, x: jax.Array, hidden: jax.Array, start: jax.Array) -> jax.Array:
        width = self.width
        # the input projections of all steps at once; only the recurrent product is sequential
        projected = nn.Dense(
            3 * width,
            kernel_init=nn.initializers.orthogonal(1.0),
            bias_init=nn.initializers.zeros,
            name="input",
        )(x)
        kernel = self.param("recurrent_kernel", nn.initializers.orthogonal(1.0), (width, 3 * width))
        bias = self.param("recurrent_bias", nn.initializers.zeros, (3 * width,))

        def cell(h, step):
            inputs, starts = step
            h = h * (1.0 - starts)[..., None]
            recurrent = h @ kernel + bias
            x_r, x_z, x_n = jnp.split(inputs, 3, axis=-1)
            h_r, h_z, h_n = jnp.split(recurrent, 3, axis=-1)
            reset = jax.nn.sigmoid(x_r + h_r)
            update = jax.nn.sigmoid(x_z + h_z)
            candidate = jnp.tanh(x_n + reset * h_n)
            h = (1.0 - update) * candidate + update * h
            return h, h

        steps = (jnp.moveaxis(projected, -2, 0), jnp.moveaxis(start.astype(x.dtype), -1, 0))
        _, states = jax.lax.scan(cell, hidden, steps)
        return jnp.moveaxis(states, 0, -2)


def _features(module: nn.Module, x, hidden, start):
    """The trunk's features [..., W] (MLP), or the normalized GRU output [..., L, W] and the
    hidden states after each step [..., L, W] (recurrent)."""
    features = MLP(module.hidden, module.feature_norm, name="trunk")(x)
    if not module.recurrent:
        return features, None
    states = GRU(module.hidden[-1], name="gru")(features, hidden, start)
    return LayerNorm(epsilon=LAYER_NORM_EPS, name="gru_norm")(states), states


class Actor(nn.Module):
    """Policy network: (obs [..., D_obs], action_mask [..., A]) -> Gaussian or Categorical.

    ``action_mask`` is the per-dimension mask of real action dimensions for a Gaussian policy,
    and the availability of each action for a categorical one. With ``recurrent``:
    (obs [..., L, D_obs], action_mask [..., L, A], hidden [..., H], start [..., L]) ->
    (distribution over [..., L], hidden states after each step [..., L, H]).
    """

    hidden: Sequence[int]
    action_dim: int
    discrete: bool
    feature_norm: bool = True
    head_gain: float = 0.01
    std_x_coef: float = 1.0
    std_y_coef: float = 0.5
    recurrent: bool = False

    @nn.compact
    def __call__(
        self,
        obs: jax.Array,
        action_mask: jax.Array,
        hidden: jax.Array | None = None,
        start: jax.Array | None = None,
    ):
        features, states = _features(self, obs, hidden, start)
        head = nn.Dense(
            self.action_dim,
            kernel_init=nn.initializers.orthogonal(self.head_gain),
            bias_init=nn.initializers.zeros,
            name="head",
        )(features)
        if self.discrete:
            dist = Categorical.from_logits(head, action_mask)
            return (dist, states) if self.recurrent else dist
        log_std = self.param(
            "log_std",
            lambda _, shape: jnp.full(shape, self.std_x_coef, jnp.float32),
            (self.action_dim,),
        )
        std = self.std_y_coef * jax.nn.sigmoid(log_std / self.std_x_coef)
        dist = Gaussian(head, jnp.broadcast_to(std, head.shape), action_mask)
        return (dist, states) if self.recurrent else dist


class Critic(nn.Module):
    """State-value network: inputs [..., D] -> values [...] (in normalized units with ValueNorm).

    With ``recurrent``: (inputs [..., L, D], hidden [..., H], start [..., L]) -> (values [..., L],
    hidden states after each step [..., L, H]).
    """

    hidden: Sequence[int]
    feature_norm: bool = True
    recurrent: bool = False

    @nn.compact
    def __call__(
        self, x: jax.Array, hidden: jax.Array | None = None, start: jax.Array | None = None
    ):
        features, states = _features(self, x, hidden, start)
        value = nn.Dense(
            1,
            kernel_init=nn.initializers.orthogonal(1.0),
            bias_init=nn.initializers.zeros,
            name="head",
        )(features)
        return (value[..., 0], states) if self.recurrent else value[..., 0]
