"""The actors and the critics trained at once on two threads (training/overlap.py): the same
numbers as the one-program update, and the same run either way."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from lvmarl.config.train import make_config, make_task
from lvmarl.rollout.acting import Acting
from lvmarl.runs.program_store import compile_together
from lvmarl.training.learner import Learner
from lvmarl.training.loop import train
from lvmarl.training.overlap import OverlappedUpdate, side_lowerings

SMALL = dict(
    env="mpe/simple_spread",
    n_envs=2,
    rollout_len=10,
    hidden=(8, 8),
    ppo_epochs=2,
    num_minibatches=2,
    critic_epochs=2,
    critic_minibatches=2,
)


def _leaves_equal(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize(
    "keys",
    [
        # a critic and an actor per agent (the sequential scheme and a centralized critic: the
        # runs below); one actor on the pooled samples; the shared actor's sequential scheme;
        # CoPPO's joint minibatches
        {"algo": "ippo", "action_space": "discrete"},
        {"algo": "mappo"},
        pytest.param({"algo": "clip_happo", "share_actor": True}, marks=pytest.mark.slow),
        pytest.param({"algo": "coppo"}, marks=pytest.mark.slow),
        pytest.param(
            {"algo": "mappo", "state": "FP", "recurrent": True, "chunk_length": 5},
            marks=pytest.mark.slow,
        ),
    ],
    ids=["ippo", "mappo", "clip_happo-shared", "coppo", "mappo-FP-recurrent"],
)
def test_overlapped_update_computes_the_update(keys):
    """Two seeds' ``prepare``, their shuffles drawn from the states alone, then the two sides'
    programs called from two threads give the states and metrics of ``update_seeds`` (one
    program, the shuffles drawn inside it): bit for bit with MLP networks, to float32 rounding
    with recurrent ones."""
    config = make_config({**SMALL, **keys, "seeds": 2})
    learner = Learner(config, make_task(config))
    seed_keys = jax.random.split(jax.random.PRNGKey(7), 2)
    states = learner.init_seeds(seed_keys)
    acting = Acting(learner)
    _, trajectories = jax.jit(jax.vmap(acting.rollout))(
        states, acting.init_rollout_seeds(seed_keys)
    )
    expected_states, expected_metrics = jax.jit(learner.update_seeds)(states, trajectories)

    lowerings = {
        "prepare": lambda _: learner.lower_prepare(states, trajectories),
        **side_lowerings(learner, lambda lowered: (states, lowered["prepare"].out_info)),
    }
    programs = compile_together(lowerings)
    update = OverlappedUpdate(programs)
    shuffles = update.shuffle(states)
    new_states, metrics = update(states, programs["prepare"](states, trajectories), shuffles)
    update.close()

    assert jax.tree.structure(metrics) == jax.tree.structure(expected_metrics)
    if not keys.get("recurrent"):
        _leaves_equal(new_states, expected_states)
        _leaves_equal(metrics, expected_metrics)
    else:  # the GRU's fused kernels differ between the programs: float32's last bits
        for got, want in zip(
            jax.tree.leaves((new_states, metrics)),
            jax.tree.leaves((expected_states, expected_metrics)),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "env", ["mpe/simple_spread", "pettingzoo/mpe2_simple_spread"], ids=["jax", "host"]
)
def test_a_run_is_the_same_with_and_without_overlap(tmp_path, env):
    """metrics.csv of a JAX task's run and of a host task's run, byte for byte, with the
    overlapped update (the CPU default) and with one program."""
    keys = dict(
        SMALL,
        env=env,
        algo="happo",
        seeds=2,
        total_steps=60,
        log_interval=2,
        eval_interval=2,
        eval_episodes=2,
        progress=False,
    )
    assert make_config(keys).overlap  # the default on a CPU
    train(make_config({**keys, "overlap": True}), out=tmp_path / "on")
    train(make_config({**keys, "overlap": False}), out=tmp_path / "off")
    on = (tmp_path / "on" / "metrics.csv").read_bytes()
    assert on == (tmp_path / "off" / "metrics.csv").read_bytes()
    assert len(on.splitlines()) == 1 + 2 * 3  # the header, 3 iterations of 2 seeds


def test_overlap_defaults_to_the_products_size_on_a_cpu():
    """On a CPU the default overlaps MLP networks where an update step's samples times its
    widest layer are at most ``OVERLAP_MAX_PRODUCT`` (JaxMARL's IPPO settings), not at the
    paper's MPE setting (4,000 samples of 128 units) nor recurrent networks, and a given value
    is kept."""
    from lvmarl.config.train import OVERLAP_MAX_PRODUCT

    assert jax.default_backend() == "cpu"
    peer = dict(n_envs=16, rollout_len=128, hidden=(64, 64), num_minibatches=4)
    assert make_config({**peer, "critic_minibatches": 4}).overlap
    # the largest minibatch decides: one critic minibatch of all 2,048 samples
    assert 2048 * 64 <= OVERLAP_MAX_PRODUCT and make_config(peer).overlap
    assert 4000 * 128 > OVERLAP_MAX_PRODUCT and not make_config({}).overlap
    assert make_config({"overlap": True}).overlap
    assert not make_config({**peer, "overlap": False}).overlap
    # not by default where it changes float32's last bits
    assert not make_config({**peer, "recurrent": True, "chunk_length": 8}).overlap
    assert make_config({**peer, "recurrent": True, "chunk_length": 8, "overlap": True}).overlap
