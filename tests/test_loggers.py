"""``lvmarl train logger=...``: TensorBoard event files and an offline W&B run under the run
folder, with no network; an unknown logger or a missing package is a one-line error before
anything is written. One tiny training run (one compilation, marked slow)."""

from __future__ import annotations

import csv
import importlib.util
import struct

import numpy as np
import pytest

from lvmarl import cli
from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.logging import loggers
from lvmarl.logging.metrics import column_name, flatten_iteration, logger_tag, logger_tags

TINY = [
    "env=mpe/simple_spread",
    "n_envs=2",
    "rollout_len=25",
    "total_steps=100",
    "hidden=16,16",
    "ppo_epochs=1",
    "critic_epochs=1",
    "progress=false",
    "eval_episodes=2",
]


def read_scalars(path):
    """{tag: [(step, value), ...]} of a TensorBoard event file (TFRecord framing: an 8-byte
    length, its 4-byte CRC, the Event message, its 4-byte CRC)."""
    from tensorboardX.proto import event_pb2

    data = path.read_bytes()
    found, at = {}, 0
    while at < len(data):
        length = struct.unpack("<Q", data[at : at + 8])[0]
        event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
        at += 12 + length + 4
        for value in event.summary.value:
            found.setdefault(value.tag, []).append((event.step, value.simple_value))
    return found


def test_scalar_names():
    """Each number's column and logger name are made together from its metric and index."""
    assert column_name("adv_variance", "position", 2) == "adv_var_pos_2"
    assert logger_tag("adv_variance", "position", 2) == "adv_var/pos_2"
    assert column_name("approx_kl", "agent", 0) == "approx_kl_agent_0"
    assert logger_tag("approx_kl", "agent", 0) == "approx_kl/agent_0"
    assert column_name("train_return") == logger_tag("train_return") == "train_return"
    # one iteration of two agents (stacked [iterations, ...]), as the training loop gets it
    metrics = UpdateMetrics(
        scalars={"critic_loss": np.array([0.5])},
        by_position={"adv_variance": np.array([[1.0, 0.75]]), "order": np.array([[1, 0]])},
        by_agent={"approx_kl": np.array([[0.01, 0.02]])},
    )
    row = flatten_iteration(metrics, 0)
    assert row == {
        "critic_loss": 0.5,
        "adv_var_pos_0": 1.0,
        "adv_var_pos_1": 0.75,
        "order_pos_0": 1,
        "order_pos_1": 0,
        "approx_kl_agent_0": 0.01,
        "approx_kl_agent_1": 0.02,
    }
    tags = logger_tags(metrics)
    assert tags["adv_var_pos_1"] == "adv_var/pos_1" and tags["order_pos_0"] == "order/pos_0"
    assert tags["approx_kl_agent_1"] == "approx_kl/agent_1" and tags["critic_loss"] == "critic_loss"
    full = {"seed": 1, "iteration": 2, "env_steps": 100, "eval_return": "", **row}
    assert loggers.scalars(full, tags) == {tags[column]: value for column, value in row.items()}
    row = {"seed": 1, "iteration": 2, "env_steps": 100, "eval_return": "", "critic_loss": 0.5}
    assert loggers.scalars(row, {}) == {"critic_loss": 0.5}


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err
    assert err.startswith("lvmarl: error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err


def test_unknown_logger(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["train", *TINY, "logger=csv,mlflow", f"out={out}"]) == 2
    _one_line_error(capsys, "'mlflow'", "csv, tensorboard, wandb")
    assert not out.exists()


@pytest.mark.parametrize("name, module", [("tensorboard", "tensorboardX"), ("wandb", "wandb")])
def test_missing_package(name, module, tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == module else real(n, *a)
    )
    out = tmp_path / "run"
    assert cli.main(["train", *TINY, f"logger=csv,{name}", f"out={out}"]) == 2
    _one_line_error(capsys, f"logger={name}", module, f"lvmarl[{name}]")
    assert not out.exists()


@pytest.mark.slow  # a training run: its compilation alone takes a minute or two on 2 cores
def test_tensorboard_and_offline_wandb(tmp_path, monkeypatch):
    pytest.importorskip("tensorboardX")
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    # any attempt to reach W&B's servers would go here and fail
    monkeypatch.setenv("WANDB_BASE_URL", "http://127.0.0.1:9")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    args = ["train", *TINY, "logger=csv,tensorboard,wandb", f"out={out}", "compile_cache=off"]
    assert cli.main(args) == 0
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2  # two iterations of 50 steps

    events = list((out / "tensorboard" / "seed_0").glob("events.out.tfevents.*"))
    assert len(events) == 1
    scalars = read_scalars(events[0])
    assert {"train_return", "adv_var/pos_2", "approx_kl/agent_0", "eval_return"} <= set(scalars)
    assert [step for step, _ in scalars["adv_var/pos_1"]] == [50, 100]
    assert [value for _, value in scalars["adv_var/pos_1"]] == pytest.approx(
        [float(r["adv_var_pos_1"]) for r in rows], rel=1e-6
    )

    offline = list((out / "wandb").glob("offline-run-*"))
    assert len(offline) == 1
    assert list(offline[0].glob("*.wandb"))
    assert not list((out / "wandb").glob("run-*"))  # no online run
