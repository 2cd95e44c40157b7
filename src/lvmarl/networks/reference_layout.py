"""Parameters in the reference's layout (HARL's torch modules) to and from our flax parameters.

The reference names its tensors by ``named_parameters()`` of its torch modules; a TRPO flat vector
is the concatenation of their row-major values in that order. For hidden sizes ``h_0 … h_{L-1}``,
an input of width ``D`` and ``A`` action outputs, the correspondence is (``i`` = 0 … L-1):

====================================  ===========  ===============================  ==========
reference (torch)                     torch shape  ours (under ``params``)          our shape
====================================  ===========  ===============================  ==========
``base.feature_norm.weight``          [D]          ``trunk/feature_norm/scale``     [D]
``base.feature_norm.bias``            [D]          ``trunk/feature_norm/bias``      [D]
``base.mlp.fc.{3i}.weight``           [h_i, in]    ``trunk/dense_i/kernel``         [in, h_i]
``base.mlp.fc.{3i}.bias``             [h_i]        ``trunk/dense_i/bias``           [h_i]
``base.mlp.fc.{3i+2}.weight``         [h_i]        ``trunk/norm_i/scale``           [h_i]
``base.mlp.fc.{3i+2}.bias``           [h_i]        ``trunk/norm_i/bias``            [h_i]
``act.action_out.log_std``            [A]          ``log_std``                      [A]
``act.action_out.fc_mean.weight``     [A, h]       ``head/kernel``                  [h, A]
``act.action_out.fc_mean.bias``       [A]          ``head/bias``                    [A]
``act.action_out.linear.weight``      [A, h]       ``head/kernel``                  [h, A]
``act.action_out.linear.bias``        [A]          ``head/bias``                    [A]
``v_out.weight``                      [1, h]       ``head/kernel``                  [h, 1]
``v_out.bias``                        [1]          ``head/bias``                    [1]
====================================  ===========  ===============================  ==========

``in`` is ``D`` for ``i = 0`` and ``h_{i-1}`` after; ``h = h_{L-1}``. The reference's MLP is one
``nn.Sequential`` of (Linear, ReLU, LayerNorm) triples, hence the indices ``3i`` and ``3i+2``.
A torch Linear computes ``x @ W.T + b``, so its weight is transposed into a flax kernel; every
other tensor is copied as is. The Gaussian rows apply to a continuous actor, the ``linear`` rows
to a categorical one, the ``v_out`` rows to a critic. Within the reference order the Gaussian's
``log_std`` comes *before* ``fc_mean`` (it is registered on the distribution module itself),
which is why flat vectors must go through this module rather than through a pytree flattening.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from lvmarl.networks.mlp import Actor, Critic

# (reference name, path under ``params``, whether the tensor is a torch Linear weight)
_Entry = tuple[str, tuple[str, ...], bool]


def _trunk_entries(num_layers: int, feature_norm: bool) -> list[_Entry]:
    entries: list[_Entry] = []
    if feature_norm:
        entries += [
            ("base.feature_norm.weight", ("trunk", "feature_norm", "scale"), False),
            ("base.feature_norm.bias", ("trunk", "feature_norm", "bias"), False),
        ]
    for i in range(num_layers):
        entries += [
            (f"base.mlp.fc.{3 * i}.weight", ("trunk", f"dense_{i}", "kernel"), True),
            (f"base.mlp.fc.{3 * i}.bias", ("trunk", f"dense_{i}", "bias"), False),
            (f"base.mlp.fc.{3 * i + 2}.weight", ("trunk", f"norm_{i}", "scale"), False),
            (f"base.mlp.fc.{3 * i + 2}.bias", ("trunk", f"norm_{i}", "bias"), False),
        ]
    return entries


def _actor_entries(num_layers: int, discrete: bool, feature_norm: bool) -> list[_Entry]:
    if discrete:
        head = [
            ("act.action_out.linear.weight", ("head", "kernel"), True),
            ("act.action_out.linear.bias", ("head", "bias"), False),
        ]
    else:
        head = [
            ("act.action_out.log_std", ("log_std",), False),
            ("act.action_out.fc_mean.weight", ("head", "kernel"), True),
            ("act.action_out.fc_mean.bias", ("head", "bias"), False),
        ]
    return _trunk_entries(num_layers, feature_norm) + head


def _critic_entries(num_layers: int, feature_norm: bool) -> list[_Entry]:
    return _trunk_entries(num_layers, feature_norm) + [
        ("v_out.weight", ("head", "kernel"), True),
        ("v_out.bias", ("head", "bias"), False),
    ]


def _check_against_module(
    variables: dict[str, Any], module: Any, in_dim: int, out_dim: int
) -> None:
    """Raise unless ``variables`` has exactly the structure and shapes ``module.init`` gives."""
    inputs = (jnp.zeros((1, in_dim)),)
    if isinstance(module, Actor):
        inputs += (jnp.ones((1, out_dim)),)
    expected = jax.eval_shape(module.init, jax.random.PRNGKey(0), *inputs)
    expected_shapes = jax.tree.map(lambda x: x.shape, expected)
    actual_shapes = jax.tree.map(lambda x: x.shape, variables)
    if expected_shapes != actual_shapes:
        raise ValueError(
            f"reference tensors do not fit {module}: got (ours, transposed) {actual_shapes},"
            f" expected {expected_shapes}"
        )


def _import(tensors: Mapping[str, np.ndarray], entries: list[_Entry]) -> dict[str, Any]:
    names = {name for name, _, _ in entries}
    missing = sorted(names - set(tensors))
    if missing:
        raise ValueError(f"reference tensors missing: {missing}")
    unknown = sorted(set(tensors) - names)
    if unknown:
        raise ValueError(f"reference tensors with no counterpart in our network: {unknown}")
    params: dict[str, Any] = {}
    for name, path, is_linear_weight in entries:
        value = jnp.asarray(tensors[name], jnp.float32)
        if is_linear_weight:
            if value.ndim != 2:
                raise ValueError(f"{name} should be a [out, in] matrix, got shape {value.shape}")
            value = value.T
        node = params
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    return {"params": params}


def _export(variables: Mapping[str, Any], entries: list[_Entry]) -> dict[str, np.ndarray]:
    tensors: dict[str, np.ndarray] = {}
    for name, path, is_linear_weight in entries:
        node: Any = variables["params"]
        for key in path:
            node = node[key]
        value = np.asarray(node, np.float32)
        tensors[name] = value.T if is_linear_weight else value
    return tensors


def _num_layers(variables: Mapping[str, Any]) -> int:
    return sum(key.startswith("dense_") for key in variables["params"]["trunk"])


def _has_feature_norm(variables: Mapping[str, Any]) -> bool:
    return "feature_norm" in variables["params"]["trunk"]


def actor_params_from_reference(
    tensors: Mapping[str, np.ndarray],
    hidden: Sequence[int],
    discrete: bool,
    feature_norm: bool = True,
) -> dict[str, Any]:
    """Reference actor tensors (name -> torch-layout array) -> variables for ``Actor``.

    The result has the structure of ``Actor(hidden, A, discrete, feature_norm).init(...)``:
    ``{"params": {"trunk": ..., "head": {"kernel": [h, A], "bias": [A]}, "log_std": [A]}}``
    (no ``log_std`` for a categorical actor). Raises ``ValueError`` on a missing tensor, a tensor
    we have no counterpart for (e.g. a recurrent layer), or shapes that disagree with ``hidden``.
    """
    entries = _actor_entries(len(hidden), discrete, feature_norm)
    variables = _import(tensors, entries)
    params = variables["params"]
    action_dim = params["head"]["bias"].shape[0]
    module = Actor(tuple(hidden), action_dim, discrete, feature_norm)
    _check_against_module(
        variables, module, params["trunk"]["dense_0"]["kernel"].shape[0], action_dim
    )
    return variables


def critic_params_from_reference(
    tensors: Mapping[str, np.ndarray], hidden: Sequence[int], feature_norm: bool = True
) -> dict[str, Any]:
    """Reference V-network tensors -> variables for ``Critic`` (``head/kernel`` [h, 1])."""
    entries = _critic_entries(len(hidden), feature_norm)
    variables = _import(tensors, entries)
    in_dim = variables["params"]["trunk"]["dense_0"]["kernel"].shape[0]
    _check_against_module(variables, Critic(tuple(hidden), feature_norm), in_dim, 1)
    return variables


def actor_params_to_reference(
    variables: Mapping[str, Any], discrete: bool
) -> dict[str, np.ndarray]:
    """Variables of an ``Actor`` -> reference tensors, in the reference's parameter order.

    Inverse of ``actor_params_from_reference``; ``to_flat_reference`` of the result is the
    reference's flat TRPO vector of these parameters.
    """
    entries = _actor_entries(_num_layers(variables), discrete, _has_feature_norm(variables))
    return _export(variables, entries)


def critic_params_to_reference(variables: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Variables of a ``Critic`` -> reference tensors, in the reference's parameter order."""
    entries = _critic_entries(_num_layers(variables), _has_feature_norm(variables))
    return _export(variables, entries)


def flat_layout(tensors: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """The layout (``{"name", "shape", "offset", "size"}`` per tensor, in mapping order) of the
    flat vector that concatenates ``tensors``; the same format as a golden file's
    ``flat_layout``."""
    layout, offset = [], 0
    for name, value in tensors.items():
        size = int(np.size(value))
        layout.append(
            {"name": name, "shape": list(np.shape(value)), "offset": offset, "size": size}
        )
        offset += size
    return layout


def from_flat_reference(
    flat: np.ndarray, layout: Sequence[Mapping[str, Any]]
) -> dict[str, np.ndarray]:
    """Split a reference flat vector [N] into named torch-layout tensors, in layout order.

    Works on numpy and jax arrays alike (and under ``jit``), so that derivatives with respect to
    a reference-ordered flat vector can be taken through ``actor_params_from_reference``.
    """
    total = sum(int(entry["size"]) for entry in layout)
    if np.shape(flat) != (total,):
        raise ValueError(f"flat vector has shape {np.shape(flat)}, the layout describes ({total},)")
    tensors = {}
    for entry in layout:
        start = int(entry["offset"])
        chunk = flat[start : start + int(entry["size"])]
        tensors[entry["name"]] = chunk.reshape(tuple(entry["shape"]))
    return tensors


def to_flat_reference(
    tensors: Mapping[str, np.ndarray], layout: Sequence[Mapping[str, Any]]
) -> np.ndarray:
    """Concatenate named torch-layout tensors into the reference flat vector [N] of ``layout``."""
    total = sum(int(entry["size"]) for entry in layout)
    flat = np.zeros(total, np.result_type(*[np.asarray(t).dtype for t in tensors.values()]))
    if set(tensors) != {entry["name"] for entry in layout}:
        raise ValueError("the tensors' names differ from the layout's")
    for entry in layout:
        value = np.asarray(tensors[entry["name"]])
        if list(value.shape) != list(entry["shape"]):
            raise ValueError(f"{entry['name']} has shape {value.shape}, layout {entry['shape']}")
        start = int(entry["offset"])
        flat[start : start + int(entry["size"])] = value.ravel()
    return flat
