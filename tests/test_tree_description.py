"""tree_description.py: a pytree's structure as plain data and back, and what a crafted
description cannot make it do."""

from __future__ import annotations

import collections
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
import pytest
from flax import struct

from lvmarl.algorithms.value_norm import ValueNormState
from lvmarl.runs.tree_description import LEAF, Undescribable, describe, rebuild
from lvmarl.training.state import LearnerState


class Point(NamedTuple):
    x: jax.Array
    y: jax.Array


@struct.dataclass
class Tagged:
    value: jax.Array
    label: str = struct.field(pytree_node=False)
    sizes: tuple = struct.field(pytree_node=False)


def learner_state() -> LearnerState:
    params = {"dense": {"kernel": jnp.ones((2, 3)), "bias": jnp.zeros(3)}}
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    return LearnerState(
        actor_params=params,
        actor_opt_state=opt.init(params),
        critic_params=params,
        critic_opt_state=opt.init(params),
        value_norm=ValueNormState(jnp.zeros(1), jnp.zeros(1), jnp.zeros(())),
        key=jax.random.PRNGKey(0),
        iteration=jnp.zeros((), jnp.int32),
        env_steps=jnp.zeros((), jnp.int32),
    )


@pytest.mark.parametrize(
    "tree",
    [
        1.0,
        None,
        [1, (2, None), {"b": 3, "a": [4]}],
        {0: 1, 2: 3},  # keys that are not strings
        collections.OrderedDict(z=1, a=2),
        Point(1, (2, 3)),
        Tagged(jnp.ones(2), label="seed 0", sizes=(1, [2.5, None], True)),
        learner_state(),
    ],
)
def test_a_description_rebuilds_the_same_structure(tree):
    treedef = jax.tree.structure(tree)
    description = json.loads(json.dumps(describe(treedef)))  # plain data, through JSON
    assert rebuild(description) == treedef


def test_a_leaf_and_a_node_are_written_as_documented():
    assert describe(jax.tree.structure(Point(1, None))) == {
        "type": f"{__name__}:Point",
        "data": None,
        "children": [LEAF, {"type": "None", "data": None, "children": []}],
    }
    assert describe(jax.tree.structure({"b": 1, "a": (2,)}))["data"] == {"list": ["a", "b"]}


def test_structures_plain_data_cannot_express_are_refused():
    def local():
        class Inner(NamedTuple):
            x: int

        return Inner(1)

    for tree in (local(), collections.defaultdict(list, a=1)):
        with pytest.raises(Undescribable):
            describe(jax.tree.structure(tree))


def node(type_name: str, children: list, data=None) -> dict:
    return {"type": type_name, "data": data, "children": children}


@pytest.mark.parametrize(
    "description",
    [
        node("subprocess:Popen", [LEAF]),  # a class, but no container
        node("os:system", [LEAF]),  # not a class
        node("builtins:eval", [LEAF]),
        node("lvmarl_not_imported_module:Thing", []),  # nothing is imported
        node(f"{__name__}:Point", [LEAF]),  # a named tuple of two fields with one child
        node(f"{__name__}:Point", [LEAF, LEAF], data="x"),
        node("dict", [LEAF], data={"list": ["a", "b"]}),  # two keys, one child
        node("dict", [LEAF, LEAF], data={"list": ["a", "a"]}),
        node("dict", [LEAF], data={"list": [{"list": [1]}]}),  # an unhashable key
        node("dict", [LEAF], data=["a"]),  # a list it would have written as {"list": ...}
        node("None", [LEAF]),
        node("tuple", [LEAF], data={"set": [1]}),  # data of a kind it never writes
        node(f"{__name__}:learner_state", []),  # a function
        {"type": "tuple", "children": []},
        "leaf",
    ],
)
def test_a_crafted_description_is_refused(description):
    with pytest.raises(Undescribable):
        rebuild(description)
