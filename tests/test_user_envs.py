"""A user's PettingZoo environment from the command line (envs/user_envs.py):
``env=pettingzoo:MODULE:FACTORY[:key=value...]`` and the ``lvmarl.envs`` entry points of a
package (tests/data/entry_point_envs, put on the path instead of installed)."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
pytest.importorskip("mpe2")

from lvmarl import cli  # noqa: E402
from lvmarl.config.engine import load_yaml  # noqa: E402
from lvmarl.envs import registry, user_envs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tests" / "data" / "entry_point_envs"
EXAMPLE = "pettingzoo:examples.pettingzoo_simple_spread:make_env"
TINY = [
    "n_envs=2",
    "rollout_len=10",
    "total_steps=20",
    "hidden=16,16",
    "ppo_epochs=1",
    "critic_epochs=1",
    "eval_episodes=1",
    "progress=false",
]


@pytest.fixture
def package_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(PACKAGE))


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, repr(err)
    return err


def test_the_examples_factory_trains_from_the_command_line_and_replays(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(ROOT)  # where "examples" is found, as from the repository's root
    env = f"{EXAMPLE}:N=2:clip_actions=true"
    first, replay = tmp_path / "first", tmp_path / "replay"
    assert cli.main(["train", f"env={env}", *TINY, f"out={first}"]) == 0
    config = load_yaml(first / "config.yaml")
    assert config["env"] == env and config["action_space"] == "continuous"
    assert config["episode_length"] == 25  # mpe2's max_cycles
    assert cli.main(["train", f"config={first / 'config.yaml'}", f"out={replay}"]) == 0
    rows = (first / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2 and rows == (replay / "metrics.csv").read_text().splitlines()
    assert "finished" in capsys.readouterr().out


def test_a_reference_builds_the_task_with_its_options(package_on_path):
    task = registry.make("pettingzoo:lvmarl_test_envs:make_relay:steps=4:reward=shared")
    assert task.num_agents == 2 and task.discrete and task.episode_length == 4
    assert task.info["reward"] == "shared" and task.info["global_state"] == "concat"
    assert registry.make("pettingzoo:lvmarl_test_envs:Relay", episode_length=2).episode_length == 2
    assert not registry.is_builtin("pettingzoo:lvmarl_test_envs:make_relay")
    # the environments are built from plain data in worker processes
    env = pickle.loads(pickle.dumps(task.make_env))()
    observation = env.reset(seed=0)
    assert observation.obs.shape == (2, 1)
    both_choose_one = np.ones((2, task.action_dim), np.float32)
    assert env.step(both_choose_one).reward == 1.0  # the first agent's reward, not the sum
    env.close()


@pytest.mark.parametrize(
    ("env", "fragments"),
    [
        ("pettingzoo:lvmarl_no_such_module:make_env", ["cannot import module"]),
        ("pettingzoo:lvmarl_test_envs:make_nowhere", ["has no attribute 'make_nowhere'"]),
        ("pettingzoo:lvmarl_test_envs:np", ["lvmarl_test_envs:np is not callable"]),
        ("pettingzoo:lvmarl_test_envs:make_nothing", ["returned a dict, not a PettingZoo"]),
        ("pettingzoo:lvmarl_test_envs:make_turns", ["returned a TurnTaking", "aec_to_parallel"]),
        ("pettingzoo:lvmarl_test_envs:make_broken", ["RuntimeError: the simulator is missing"]),
        ("pettingzoo:lvmarl_test_envs:make_relay:size=3", ["unexpected keyword argument"]),
        ("pettingzoo:lvmarl_test_envs:make_relay:steps", ["option 'steps' is not key=value"]),
        ("pettingzoo:lvmarl_test_envs:make_relay:steps=2:steps=3", ["given twice"]),
        ("pettingzoo:lvmarl_test_envs:make_relay:reward=mean", ["reward must be one of"]),
        ("pettingzoo:lvmarl_test_envs:make_relay:clip_actions=2", ["true or false"]),
        ("pettingzoo:lvmarl_test_envs", ["is not of the form pettingzoo:MODULE:FACTORY"]),
        ("pettingzoo:lvmarl_test_envs:make relay", ["is not of the form"]),
    ],
)
def test_each_mistake_is_one_line_exit_2_and_nothing_written(
    env, fragments, tmp_path, monkeypatch, capsys, package_on_path
):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    assert cli.main(["train", f"env={env}", *TINY, f"out={out}"]) == 2
    err = one_line_error(capsys)
    for fragment in [f"env {env!r}", *fragments]:
        assert fragment in err, err
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_checks_the_reference_before_it_writes(tmp_path, capsys, package_on_path):
    out = tmp_path / "sweep"
    env = "pettingzoo:lvmarl_test_envs:make_relay:steps=2,pettingzoo:lvmarl_test_envs:make_nothing"
    assert cli.main(["sweep", f"env={env}", *TINY, f"out={out}"]) == 2
    assert "returned a dict" in one_line_error(capsys) and not out.exists()


ENTRY_POINTS = """
import warnings
from lvmarl import cli
from lvmarl.envs import registry

with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    cli.main(["list"])
print("warned:", *sorted(str(w.message) for w in caught), sep="\\n")
task = registry.make("tiny/relay:steps=5")
print("built:", task.name, task.num_agents, task.episode_length)
try:
    registry.make("tiny/missing")
except ValueError as error:
    print("refused:", error)
"""


def test_an_entry_point_is_listed_and_builds_its_environment():
    path = os.pathsep.join([str(PACKAGE), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    done = subprocess.run(
        [sys.executable, "-c", ENTRY_POINTS],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": path},
    )
    lines = done.stdout.splitlines()
    assert "  tiny/relay" in lines and "  tiny/missing" in lines
    assert "built: tiny/relay:steps=5 2 5" in lines
    assert (
        "refused: env 'tiny/missing': cannot import module 'lvmarl_no_such_module' "
        "(No module named 'lvmarl_no_such_module')" in lines
    )
    # a name of lvmarl's own is not taken over
    assert "  smax/3m" in lines[: lines.index("warned:")]  # the SMAX map, listed once
    assert lines[: lines.index("warned:")].count("  smax/3m") == 1
    assert any("entry point smax/3m = lvmarl_test_envs:make_relay is left out" in x for x in lines)


def test_references_are_parsed_as_documented():
    reference = user_envs.parse("pettingzoo:pkg.mod:Env.make:N=5:ratio=0.5:clip_actions=true:x=a")
    assert (reference.module, reference.attribute) == ("pkg.mod", "Env.make")
    assert reference.factory_options == (("N", 5), ("ratio", 0.5), ("x", "a"))
    assert reference.adapter_options == {"clip_actions": True}
    assert user_envs.entry_point_reference("other", {"tiny/relay": "m:f"}) is None
    named = user_envs.entry_point_reference("tiny/relay:N=none", {"tiny/relay": "m:f [extra]"})
    assert (named.module, named.attribute, named.options) == ("m", "f", (("N", None),))
