"""A short learning test on SMAX: clip_happo must learn to win smax/3m (three marines against
three heuristic marines) within 48k steps.

Configuration: the SMAX preset (FP state, 5 actor and 5 critic epochs, one minibatch, lr 5e-4,
clip 0.2, entropy 0.01, γ 0.99) with a smaller MLP 64×64 and shorter iterations, 16
environments × 50 steps, for 60 iterations, seed 0. The measure is the training win rate (the
stochastic policies' episodes that ended in an iteration), averaged over the last 10 iterations;
no evaluation program is compiled, which saves a third of the compile time.

Calibration (2-core machine), seeds 0 and 1: the win rate is exactly 0 over the first 13
iterations of both seeds (an untrained policy never wins 3m), and over iterations 51–60 it
averages 0.238 and 0.242 (over 31–40: 0.119 and 0.159; over 91–100: 0.433 and 0.415). The
threshold, 0.1, is less than half of the calibrated values, and far above the untrained 0.
The test takes about 60-70 s of CPU time, 80% of it compilation (SMAX's step alone compiles in
tens of seconds); it is marked ``slow``.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_task, preset_for
from lvmarl.training.learner import Learner
from lvmarl.training.program import TrainingProgram

THRESHOLD = 0.1
ITERATIONS, CHUNK = 60, 10
LEARNING = dict(
    preset_for("clip_happo", "smax/3m"),
    algo="clip_happo",
    env="smax/3m",
    seed=0,
    n_envs=16,
    rollout_len=50,
    hidden=(64, 64),
    total_steps=ITERATIONS * 16 * 50,
    progress=False,
)


@pytest.mark.learning
@pytest.mark.slow
def test_clip_happo_learns_to_win_3m():
    config = build(TrainConfig, LEARNING)
    assert config.state == "FP"
    learner = Learner(config, make_task(config))
    keys = jax.random.PRNGKey(config.seed)[None]
    program = TrainingProgram(learner)
    states, rollouts = learner.init_seeds(keys), program.acting.init_rollout_seeds(keys)
    run = program.compile_chunk(states, rollouts, CHUNK)
    wins = []
    for _ in range(ITERATIONS // CHUNK):
        states, rollouts, metrics = run(states, rollouts)
        wins.extend(np.asarray(metrics["win_rate"][0]).tolist())
    assert np.all(np.isfinite(wins))
    first, last = np.mean(wins[:10]), np.mean(wins[-10:])
    assert first <= 0.02  # calibrated: exactly 0
    assert last >= THRESHOLD, f"win rate {first:.3f} -> {last:.3f} (< {THRESHOLD})"
