"""The shuffle of the epochs' minibatches: ``minibatches.permutation`` is jax's permutation,
computed another way, and ``_stable_order`` is a stable sort."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.algorithms.minibatches import _stable_order, permutation


@pytest.mark.parametrize("n", [1, 2, 3, 100, 511, 512, 513, 2048, 6144, 40_000, 65_536, 70_000])
def test_permutation_is_jax_permutation(n):
    for seed in range(3):
        key = jax.random.PRNGKey(1000 * seed + n)
        expected = jax.jit(lambda k: jax.random.permutation(k, n))(key)
        got = jax.jit(lambda k: permutation(k, n))(key)
        assert got.dtype == expected.dtype
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("n, distinct", [(50, 3), (1000, 7), (6000, 2**32 - 1)])
def test_stable_order_sorts_stably_with_ties(n, distinct):
    """Keys with many ties (and keys at both ends of uint32): the order sorts the keys, and
    equal keys keep their positions' order, as numpy's stable argsort does."""
    rng = np.random.default_rng(n)
    keys = rng.integers(0, distinct, size=n, dtype=np.uint64).astype(np.uint32)
    if distinct > n:
        keys[:2] = [0, np.iinfo(np.uint32).max]
    order = np.asarray(jax.jit(_stable_order)(jnp.asarray(keys)))
    np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
