"""A short learning test on a host task: clip_happo on MaMuJoCo HalfCheetah-2x3 (two agents,
three actuators each, the paper's fully observable mode, Gymnasium's v5 model), stepped from
Python through the same compiled update as the JAX tasks.

Configuration: 10 environments × 100 steps per iteration, 100-step episodes (a truncation),
MLP 64×64, 5 actor and critic epochs, clip 0.2, lr 5e-4, no entropy bonus, 20 iterations
(20k steps), seed 0, 20 deterministic evaluation episodes.

Calibration (2-core machine, seeds 0 and 1 in one run; eval return every 10k steps):
    seed 0: −0.47 → 85.0 (10k) → 155.1 (20k) → 138.6 (30k) → 129.9 (40k)
    seed 1: −0.01 → 45.4 (10k) →  73.5 (20k) → 111.2 (30k) → 134.6 (40k)
The untrained policies' returns differ by 0.5 between the two seeds. The margin, 30, is less
than half the smallest improvement observed at 20k steps (73.5) and sixty times the
no-learning difference.
"""

from __future__ import annotations

import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig
from lvmarl.training.loop import train

MARGIN = 30.0
LEARNING = dict(
    env="mamujoco/HalfCheetah-2x3",
    algo="clip_happo",
    seed=0,
    episode_length=100,
    n_envs=10,
    rollout_len=100,
    total_steps=20_000,
    hidden=(64, 64),
    ppo_epochs=5,
    critic_epochs=5,
    clip=0.2,
    value_clip=0.2,
    lr=5e-4,
    critic_lr=5e-4,
    entropy_coef=0.0,
    lr_decay=False,
    num_minibatches=1,
    critic_minibatches=1,
    eval_interval=0,
    eval_episodes=20,
    log_interval=10,
    progress=False,
)


@pytest.mark.learning
def test_clip_happo_improves_on_halfcheetah_2x3(tmp_path):
    config = build(TrainConfig, dict(LEARNING, out=str(tmp_path / "run")))
    summary = train(config)
    initial = summary["initial_eval_return"][0]
    final = summary["final_eval_return"][0]
    assert final - initial >= MARGIN, (
        f"eval return {initial:.2f} -> {final:.2f} (improvement {final - initial:.2f} "
        f"< margin {MARGIN})"
    )
