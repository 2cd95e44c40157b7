"""The program store (training/program_store.py): a second compile of the same function for the
same shapes loads its lowered program instead of tracing it, and computes the same numbers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.config import build
from lvmarl.training import program_store
from lvmarl.training.config import TrainConfig
from lvmarl.training.loop import train
from lvmarl.training.program_store import ProgramStore, compile_program, store_for

TINY = dict(n_envs=4, rollout_len=25, hidden=(16, 16), ppo_epochs=1, critic_epochs=1)


class Pair(NamedTuple):
    total: jax.Array
    scaled: dict[str, jax.Array]


def traced_function(state: dict[str, jax.Array], x: jax.Array) -> Pair:
    return Pair(state["w"] @ x + state["b"], {"x": 2.0 * x})


def arguments(n: int = 3):
    state = {"w": jnp.arange(n * n, dtype=jnp.float32).reshape(n, n), "b": jnp.ones(n)}
    return state, jnp.linspace(0.0, 1.0, n)


@pytest.fixture
def store_on(monkeypatch):
    monkeypatch.delenv(program_store.STORE_ENV, raising=False)


def count_exports(monkeypatch) -> list[str]:
    exported: list[str] = []
    original = ProgramStore._export

    def spy(self, fn, leaves, in_tree, path):
        exported.append(path.name.split("-")[0])
        return original(self, fn, leaves, in_tree, path)

    monkeypatch.setattr(ProgramStore, "_export", spy)
    return exported


def test_second_compile_loads_and_gives_the_same_numbers(tmp_path, monkeypatch):
    exported = count_exports(monkeypatch)
    args = arguments()
    first = ProgramStore(tmp_path, "identity")
    expected = compile_program(None, "f", traced_function, *args)(*args)
    out_first = compile_program(first, "f", traced_function, *args)(*args)
    second = ProgramStore(tmp_path, "identity")
    out_second = compile_program(second, "f", traced_function, *args)(*args)
    assert exported == ["f"] and first.loaded == [] and second.loaded == ["f"]
    for out in (out_first, out_second):
        assert isinstance(out, Pair) and set(out.scaled) == {"x"}
        for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(expected), strict=True):
            np.testing.assert_array_equal(got, want)


def test_key_changes_with_identity_shapes_and_name(tmp_path, monkeypatch):
    exported = count_exports(monkeypatch)
    for identity, n, name in [("a", 3, "f"), ("b", 3, "f"), ("a", 4, "f"), ("a", 3, "g")]:
        args = arguments(n)
        compile_program(ProgramStore(tmp_path, identity), name, traced_function, *args)(*args)
    assert exported == ["f", "f", "f", "g"]
    assert len(list(tmp_path.glob("*.bin"))) == 4


def test_unreadable_entry_is_traced_again_and_replaced(tmp_path, monkeypatch):
    exported = count_exports(monkeypatch)
    args = arguments()
    compile_program(ProgramStore(tmp_path, "i"), "f", traced_function, *args)
    (entry,) = tmp_path.glob("*.bin")
    entry.write_bytes(b"not a program")
    store = ProgramStore(tmp_path, "i")
    out = compile_program(store, "f", traced_function, *args)(*args)
    assert exported == ["f", "f"] and store.loaded == []
    np.testing.assert_array_equal(out.scaled["x"], 2.0 * args[1])
    assert ProgramStore(tmp_path, "i")._load(entry) is not None


def test_store_for_only_builtin_tasks_with_a_cache(tmp_path, store_on, monkeypatch):
    config = build(TrainConfig, dict(TINY, total_steps=100))
    store = store_for(config, str(tmp_path))
    assert store is not None and store.folder == tmp_path / program_store.FOLDER_NAME
    assert store_for(config, None) is None
    # the output folder, the seed and how often to evaluate do not change the programs; the
    # network does
    moved = build(
        TrainConfig, dict(TINY, total_steps=100, out="elsewhere", seed=3, eval_interval=7)
    )
    assert store_for(moved, str(tmp_path)).identity == store.identity
    wider = build(TrainConfig, dict(TINY, total_steps=100, hidden=(32, 32)))
    assert store_for(wider, str(tmp_path)).identity != store.identity
    monkeypatch.setenv(program_store.STORE_ENV, "off")
    assert store_for(config, str(tmp_path)) is None


def test_store_for_refuses_a_task_of_ones_own(tmp_path, store_on):
    from lvmarl.envs import registry

    registry.register("mine/store_test", lambda **options: registry.make("majority/2", **options))
    try:
        config = build(TrainConfig, dict(TINY, env="majority/2", total_steps=100))
        assert store_for(config, str(tmp_path)) is not None
        own = replace(config, env="mine/store_test")
        assert store_for(own, str(tmp_path)) is None
    finally:  # the registry is process-wide: other tests list its names
        del registry._REGISTRY["mine/store_test"]


def test_a_second_run_traces_nothing_and_repeats_the_first(tmp_path, store_on, monkeypatch):
    exported = count_exports(monkeypatch)
    values = dict(TINY, env="majority/2", total_steps=200, eval_episodes=2, progress=False)
    values["compile_cache"] = str(tmp_path / "cache")
    runs = [tmp_path / "first", tmp_path / "second", tmp_path / "without"]
    for out in runs:
        config = build(TrainConfig, dict(values, out=str(out)))
        train(config, Path(out), store_programs=out.name != "without")
    assert sorted(exported) == ["chunk2", "evaluate", "init", "init_rollout"]
    first, second, without = ((out / "metrics.csv").read_text() for out in runs)
    assert first == second == without


def test_entry_that_does_not_fit_is_traced_again_and_replaced(tmp_path, monkeypatch):
    """An entry that reads but whose program takes other inputs (from another version, say)."""
    exported = count_exports(monkeypatch)
    small, large = arguments(3), arguments(4)
    compile_program(ProgramStore(tmp_path, "i"), "f", traced_function, *large)
    (other,) = tmp_path.glob("*.bin")
    store = ProgramStore(tmp_path, "i")
    target = store._path("f", *jax.tree.flatten(small))
    target.write_bytes(other.read_bytes())
    out = compile_program(store, "f", traced_function, *small)(*small)
    assert exported == ["f", "f"] and store.loaded == []
    np.testing.assert_array_equal(out.total, np.asarray(small[0]["w"]) @ small[1] + 1.0)
    again = ProgramStore(tmp_path, "i")
    compile_program(again, "f", traced_function, *small)
    assert again.loaded == ["f"] and not list(tmp_path.glob("*.tmp"))
