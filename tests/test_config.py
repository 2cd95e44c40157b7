"""Building a training configuration: the command line, ``train()`` from Python and a replayed
``config.yaml`` give the same configuration, presets included, and the stored file holds resolved
values only. Nothing here compiles."""

from __future__ import annotations

import pytest
import yaml

from lvmarl import cli
from lvmarl.algorithms import ALGORITHMS, AlgorithmSpec
from lvmarl.algorithms.batching import default_batch
from lvmarl.algorithms.schemes import scheme_for
from lvmarl.config.engine import ConfigError, load_yaml, save_yaml
from lvmarl.config.train import TrainConfig, make_config, make_task, preset_for
from lvmarl.training import loop
from lvmarl.training.learner import Learner

# The task with a preset: the paper trains clip_happo on simple_reference with 10 epochs.
PRESET = dict(algo="clip_happo", env="mpe/simple_reference")
SMALL = dict(n_envs=4, rollout_len=25, total_steps=100, progress=False)


class Stop(Exception):
    """Raised by a stand-in Learner: the configuration ``train()`` built is all we need."""


def config_of_train(monkeypatch, values) -> TrainConfig:
    """The configuration ``loop.train(values)`` trains with (stopped before anything compiles)."""
    seen = []

    def learner(config, task):
        seen.append(config)
        raise Stop

    monkeypatch.setattr(loop, "Learner", learner)
    with pytest.raises(Stop):
        loop.train(values)
    return seen[0]


def test_preset_exists():
    assert preset_for("clip_happo", "mpe/simple_reference") == {"ppo_epochs": 10}
    assert TrainConfig.__dataclass_fields__["ppo_epochs"].default == 5


def test_mamujoco_presets_follow_the_paper_tables():
    humanoid = make_config(algo="clip_happo", env="mamujoco/Humanoid-17x1")
    assert humanoid.hidden == (128, 128, 128) and humanoid.lr_decay
    assert (humanoid.clip, humanoid.value_clip, humanoid.ppo_epochs) == (0.1, 0.1, 5)
    assert (humanoid.episode_length, humanoid.eval_episodes) == (1000, 40)
    walker = make_config(algo="happo", env="mamujoco/Walker2d-3x2")
    assert (walker.lr, walker.critic_lr, walker.num_minibatches) == (1e-3, 1e-3, 2)
    trpo = make_config(algo="clip_hatrpo", env="mamujoco/HalfCheetah-6x1")
    assert (trpo.kl_threshold, trpo.critic_lr, trpo.value_clip) == (1e-2, 5e-4, 0.2)
    swimmer = make_config(algo="clip_happo", env="mamujoco/ManySegmentSwimmer-20x1")
    assert swimmer.hidden == (256, 256) and swimmer.max_grad_norm == 5.0
    assert swimmer.total_steps == 20_000_000 and swimmer.entropy_coef == 1e-5
    # a key given explicitly wins over the preset
    assert make_config(env="mamujoco/Ant-8x1", lr=3e-4, n_envs=5).lr == 3e-4


def test_command_line_python_and_replay_agree(tmp_path, monkeypatch):
    out = str(tmp_path / "run")
    from_cli = cli._train_config([f"{k}={v}" for k, v in {**PRESET, **SMALL, "out": out}.items()])
    from_python = make_config(**PRESET, **SMALL, out=out)
    from_train = config_of_train(monkeypatch, {**PRESET, **SMALL, "out": out})
    assert from_cli == from_python == from_train
    assert from_python.ppo_epochs == 10

    path = tmp_path / "config.yaml"
    save_yaml(from_python, path)
    stored = yaml.safe_load(path.read_text())
    assert None not in stored.values(), stored
    assert stored["share_actor"] is False
    assert stored["ppo_epochs"] == 10 and stored["update_seed_batch"] == default_batch()
    assert stored["action_space"] == "continuous" and stored["episode_length"] == 25
    replayed_cli = cli._train_config([f"config={path}", f"out={out}"])
    replayed_python = make_config(load_yaml(path))
    replayed_train = config_of_train(monkeypatch, load_yaml(path))
    assert replayed_cli == replayed_python == replayed_train == from_python


def test_explicit_values_win_over_the_preset(tmp_path):
    assert make_config(**PRESET, ppo_epochs=5).ppo_epochs == 5
    assert cli._train_config(["algo=clip_happo", "env=mpe/simple_reference", "ppo_epochs=5"]) == (
        make_config(**PRESET, ppo_epochs=5)
    )
    # A replayed file gives every key: its 5 epochs stay 5 on the preset's task.
    path = tmp_path / "config.yaml"
    save_yaml(make_config(**PRESET, ppo_epochs=5), path)
    assert cli._train_config([f"config={path}"]).ppo_epochs == 5
    # and a file that names only the task gets the preset, as the command line does
    path.write_text("algo: clip_happo\nenv: mpe/simple_reference\n")
    assert cli._train_config([f"config={path}"]).ppo_epochs == 10


def test_presets_apply_to_their_task_only():
    assert make_config().ppo_epochs == 5
    assert make_config(algo="happo", env="mpe/simple_reference").ppo_epochs == 5
    assert make_config(algo="clip_happo", env="mpe/simple_spread").ppo_epochs == 5


def test_update_seed_batch_is_resolved_when_built():
    assert make_config().update_seed_batch == default_batch()
    assert TrainConfig().update_seed_batch == default_batch()
    assert make_config(update_seed_batch="none").update_seed_batch == default_batch()
    assert make_config(update_seed_batch=0).update_seed_batch == 0
    assert make_config(update_seed_batch="3").update_seed_batch == 3


def test_task_values_are_resolved_when_built():
    assert make_config(action_space="discrete").action_space == "discrete"
    assert make_config(episode_length=40).episode_length == 40
    majority = make_config(env="majority/4", algo="happo")
    assert (majority.action_space, majority.episode_length) == ("discrete", 1)
    with pytest.raises(ConfigError, match="even"):
        make_config(env="majority/3")


# -- combinations of choices that no scheme implements --------------------------------------

# CoPPO's weight with TRPO steps: no update scheme runs it.
UNSUPPORTED = AlgorithmSpec("simultaneous", "trpo", "others_clipped", "centralized", True)


def test_a_combination_no_scheme_implements_is_rejected():
    with pytest.raises(ValueError, match="no update scheme implements"):
        scheme_for(UNSUPPORTED)
    for spec in ALGORITHMS.values():
        scheme_for(spec)


def test_unsupported_combination_is_rejected_when_the_config_is_built(monkeypatch, capsys):
    monkeypatch.setitem(ALGORITHMS, "shared_clip_happo", UNSUPPORTED)
    with pytest.raises(ConfigError, match="no update scheme implements") as error:
        make_config(algo="shared_clip_happo")
    assert "\n" not in str(error.value)
    assert (
        cli.main(["train", "algo=shared_clip_happo", *(f"{k}={v}" for k, v in SMALL.items())]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lvmarl: error: no update scheme implements")
    # and a Learner given such a configuration directly refuses it too
    config = TrainConfig(algo="shared_clip_happo", **SMALL)
    with pytest.raises(ValueError, match="no update scheme implements"):
        Learner(config, make_task(config))
