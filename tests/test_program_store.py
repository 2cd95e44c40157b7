"""The program store (runs/program_store.py): a second compile of the same function for the
same shapes loads its lowered program instead of tracing it, and computes the same numbers."""

from __future__ import annotations

import json
import pickle
import stat
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig
from lvmarl.runs import program_store
from lvmarl.runs.program_store import ProgramStore, compile_program, store_for
from lvmarl.runs.trusted_folder import UntrustedFolderWarning
from lvmarl.training.loop import train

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


# the programs a JAX task's run stores: its initializations, its evaluation, and with overlap
# (the CPU default at these sizes) the iteration's four programs, else the chunk's one
STORED = {
    True: ["evaluate", "init", "init_rollout", "rollout_and_prepare", "shuffles"]
    + ["update_actors", "update_critics"],
    False: ["chunks2", "evaluate", "init", "init_rollout"],
}


@pytest.mark.parametrize("overlap", [True, False], ids=["overlap", "one-program"])
def test_a_second_run_traces_nothing_and_repeats_the_first(
    tmp_path, store_on, monkeypatch, overlap
):
    exported = count_exports(monkeypatch)
    values = dict(TINY, env="majority/2", total_steps=200, eval_episodes=2, progress=False)
    values["compile_cache"] = str(tmp_path / "cache")
    values["overlap"] = overlap
    runs = [tmp_path / "first", tmp_path / "second", tmp_path / "without"]
    for out in runs:
        config = build(TrainConfig, dict(values, out=str(out)))
        train(config, Path(out), store_programs=out.name != "without")
    assert sorted(exported) == STORED[overlap]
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


class _Planted:
    """Unpickling this creates the marker file: a stand-in for code planted in the folder."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_pickle_planted_in_the_store_is_never_run(tmp_path, store_on, monkeypatch):
    exported = count_exports(monkeypatch)
    marker = tmp_path / "the planted code ran"
    planted = pickle.dumps(_Planted(marker))
    cache = tmp_path / "cache"
    config = build(TrainConfig, dict(TINY, env="majority/2", total_steps=100))
    store = store_for(config, str(cache))
    args = arguments()
    store.trusted()  # creates the folder
    entry = store._path("f", *jax.tree.flatten(args))
    entry.write_bytes(planted)
    entry.chmod(0o600)
    # where the first format kept its pickles, under the names it gave them
    old = cache / "programs"
    old.mkdir(mode=0o700)
    (old / entry.name).write_bytes(planted)
    out = compile_program(store, "f", traced_function, *args)(*args)
    again = store_for(config, str(cache))
    compile_program(again, "f", traced_function, *args)
    assert not marker.exists()
    assert exported == ["f"] and store.loaded == [] and again.loaded == ["f"]
    assert entry.read_bytes().startswith(program_store.MAGIC)
    np.testing.assert_array_equal(out.scaled["x"], 2.0 * args[1])


def test_entries_are_written_for_this_user_alone(tmp_path, store_on):
    config = build(TrainConfig, dict(TINY, env="majority/2", total_steps=100))
    store = store_for(config, str(tmp_path / "cache"))
    args = arguments()
    compile_program(store, "f", traced_function, *args)
    (entry,) = store.folder.glob("*.bin")
    assert stat.S_IMODE(store.folder.stat().st_mode) == 0o700
    assert stat.S_IMODE(entry.stat().st_mode) == 0o600
    line = entry.read_bytes()[len(program_store.MAGIC) :].split(b"\n", 1)[0]
    header = json.loads(line)
    assert header["format"] == 2 and header["name"] == "f"
    assert header["versions"] == {"jax": jax.__version__, "jaxlib": jax.lib.__version__}
    assert header["inputs"]["leaves"] == [[[3], "float32"], [[3, 3], "float32"], [[3], "float32"]]
    assert header["outputs"]["tree"]["type"] == f"{Pair.__module__}:Pair"


def _entry_parts(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()[len(program_store.MAGIC) :]
    line, program = data.split(b"\n", 1)
    return json.loads(line), program


def _write_entry(path: Path, header: dict, program: bytes) -> None:
    path.write_bytes(program_store.MAGIC + json.dumps(header).encode() + b"\n" + program)


@pytest.mark.parametrize(
    "change",
    [
        "program",  # a byte of the program changed: the checksum differs
        "sources",  # written by other sources of lvmarl
        "jax",  # written by another jax
        "outputs' type",  # the outputs' tree names a type that is no container
        "outputs' count",  # a tree with another number of leaves than the program's outputs
        "permissions",  # the entry is writable by other users
    ],
)
def test_an_entry_that_fails_its_checks_is_traced_again(tmp_path, monkeypatch, change):
    exported = count_exports(monkeypatch)
    args = arguments()
    compile_program(ProgramStore(tmp_path, "i"), "f", traced_function, *args)
    (entry,) = tmp_path.glob("*.bin")
    header, program = _entry_parts(entry)
    if change == "program":
        program = program[:-1] + bytes([program[-1] ^ 1])
    elif change == "sources":
        header["code"] = "0" * 64
    elif change == "jax":
        header["versions"]["jax"] = "0.0.1"
    elif change == "outputs' type":
        header["outputs"]["tree"]["type"] = "subprocess:Popen"
    elif change == "outputs' count":
        header["outputs"]["tree"]["children"].append("*")
    _write_entry(entry, header, program)
    entry.chmod(0o666 if change == "permissions" else 0o600)
    store = ProgramStore(tmp_path, "i")
    out = compile_program(store, "f", traced_function, *args)(*args)
    assert exported == ["f", "f"] and store.loaded == []
    np.testing.assert_array_equal(out.scaled["x"], 2.0 * args[1])


def test_a_store_folder_others_can_write_to_is_not_used(tmp_path, monkeypatch):
    exported = count_exports(monkeypatch)
    args = arguments()
    compile_program(ProgramStore(tmp_path, "i"), "f", traced_function, *args)
    before = sorted(tmp_path.iterdir())
    tmp_path.chmod(0o777)
    store = ProgramStore(tmp_path, "i")
    try:
        with pytest.warns(UntrustedFolderWarning, match="others can write to it"):
            out = compile_program(store, "f", traced_function, *args)(*args)
    finally:
        tmp_path.chmod(0o700)
    # compiled directly: neither read (the entry there is not loaded) nor written
    assert exported == ["f"] and store.loaded == [] and sorted(tmp_path.iterdir()) == before
    np.testing.assert_array_equal(out.total, np.asarray(args[0]["w"]) @ args[1] + 1.0)


SECOND_START = """
import json, sys
from pathlib import Path
from lvmarl.runs import program_store
from lvmarl.config.train import make_config
from lvmarl.training.loop import train

stores = []
make_store = program_store.ProgramStore.__init__

def make_and_note(self, *args):
    make_store(self, *args)
    stores.append(self)

program_store.ProgramStore.__init__ = make_and_note
values = json.loads(sys.argv[1])
train(make_config(values), Path(values["out"]), store_programs=True)
print(json.dumps(sorted(name for store in stores for name in store.loaded)))
"""


def test_a_second_process_loads_the_programs_and_repeats_the_numbers(tmp_path, store_on):
    """In a fresh interpreter: the header's checks pass and every output type is found again
    by its name."""
    values = dict(TINY, env="majority/2", total_steps=100, eval_episodes=2, progress=False)
    values["compile_cache"] = str(tmp_path / "cache")
    first = tmp_path / "first"
    train(build(TrainConfig, dict(values, out=str(first))), first, store_programs=True)
    keys = json.dumps(dict(values, out=str(tmp_path / "second")))
    done = subprocess.run(
        [sys.executable, "-c", SECOND_START, keys], capture_output=True, text=True, check=True
    )
    folder = tmp_path / "cache" / program_store.FOLDER_NAME
    stored = sorted(path.stem.rpartition("-")[0] for path in folder.glob("*.bin"))
    assert len(stored) == len(STORED[True]) and json.loads(done.stdout.splitlines()[-1]) == stored
    second = (tmp_path / "second" / "metrics.csv").read_text()
    assert (first / "metrics.csv").read_text() == second
