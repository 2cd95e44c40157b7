"""The options lvmarl compiles its programs with (``lvmarl.runs.compiler``): what they are,
that ``XLA_FLAGS`` overrides them, and that they leave every number as XLA's default level
computes it."""

from __future__ import annotations

import hashlib

import jax
import numpy as np
import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_task
from lvmarl.runs import compiler
from lvmarl.training.learner import Learner

LEVEL = "xla_backend_optimization_level"
SPLIT = "xla_cpu_parallel_codegen_split_count"


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="options of the CPU backend")
@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ("", {SPLIT: 1}),
        ("--xla_backend_optimization_level=0", {SPLIT: 1}),
        ("--xla_dump_to=/nowhere --xla_cpu_parallel_codegen_split_count=4", None),
    ],
)
def test_options_leave_flags_given_in_xla_flags_alone(monkeypatch, flags, expected):
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert compiler.compiler_options() == expected


def test_other_backends_get_xla_defaults(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert compiler.compiler_options() is None


def _update_digest(options: dict) -> str:
    """One iteration's update of a small configuration (two epochs of two shuffled
    minibatches, three independent actors and critics; continuous actions), compiled with
    ``options`` given explicitly (they override XLA_FLAGS): a digest of every output bit."""
    config = build(
        TrainConfig,
        dict(
            algo="ippo",
            n_envs=4,
            rollout_len=16,
            hidden=(16, 16),
            ppo_epochs=2,
            num_minibatches=2,
            critic_epochs=2,
            critic_minibatches=2,
            total_steps=64,
            progress=False,
        ),
    )
    learner = Learner(config, make_task(config))
    key = jax.random.PRNGKey(0)
    state = learner.init(key)
    _, trajectory = jax.jit(learner.rollout)(state, learner.init_rollout(key))
    update = jax.jit(learner.update).lower(state, trajectory).compile(compiler_options=options)
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(update(state, trajectory)):
        digest.update(np.asarray(leaf).tobytes())
    return digest.hexdigest()


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="options of the CPU backend")
def test_one_module_per_program_computes_the_same_numbers():
    """lvmarl's options give the bit-identical update of XLA's own (at XLA's default LLVM
    level, 3, and at a split count of 8 modules)."""
    xla_own = {LEVEL: 3, SPLIT: 8}
    assert _update_digest({**xla_own, **compiler.CPU_OPTIONS}) == _update_digest(xla_own)
