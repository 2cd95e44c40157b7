"""Short learning tests: each algorithm must improve its deterministic evaluation
return on MPE simple_spread (continuous actions) by a stated margin within 400k steps.

Configuration: the paper's MPE settings (n_envs 20 × rollout_len 200, 5 actor and 5 critic
epochs, lr 5e-4, clip 0.2, entropy 0.01) with a smaller 64×64 network, 400k steps (100
iterations), seed 0, and 256 evaluation episodes so that an evaluation is precise.

Calibration (2-core machine; initial → final eval return, improvement), seeds 0 and 1:
    clip_happo  −71.9 → −60.2 (+11.7)   −72.2 → −59.2 (+13.0)
    happo       −71.9 → −56.4 (+15.5)   −72.2 → −57.8 (+14.4)
    mappo       −71.9 → −57.2 (+14.7)   −72.5 → −59.6 (+12.9)
    ippo        −71.9 → −52.8 (+19.1)   −72.2 → −60.5 (+11.7)
and seed 0 again after the learner's keys were re-split (collect/learn refactor): clip_happo
+12.2, happo +13.5, mappo +15.0, ippo +14.2. The TRPO pair (δ 0.005, the MPE preset):
    clip_hatrpo −71.9 → −61.9 (+9.9)    −72.2 → −60.3 (+11.9)
    hatrpo      −71.9 → −62.3 (+9.6)    −72.2 → −59.8 (+12.4)
CoPPO (shared actor, ε₁ 0.2, ε₂ 0.1) and clip_happo with share_actor=true (interleaved scheme),
both starting from the shared actor's initialization:
    coppo              −71.9 → −56.9 (+15.0)   −72.5 → −59.7 (+12.9)
    clip_happo_shared  −71.9 → −57.3 (+14.6)   −72.5 → −59.7 (+12.9)
Seed 0 again after simple_spread moved to stacked arrays (the same dynamics, other rounding):
clip_happo −71.9 → −64.1 (+7.8) at XLA's default optimization level, −71.9 → −62.5 (+9.4) at
the level the suite compiles with (0, tests/conftest.py).
Noise: the untrained evaluation over six seeds spans −71.6 … −74.5 (std 1.0), and after one
iteration (4k steps) the change ranges from −2.8 to +2.2. The margin, 6, is more than twice the
largest no-learning change and below the smallest improvement observed (7.8).
At the suite's level a test took about 65 s in a slow hour of this machine (17 s compilation,
46 s training; 30 s and 16 s at the default level); clip_happo runs by default, the seven
others are marked ``slow``.
"""

from __future__ import annotations

import pytest

from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig
from lvmarl.training.loop import train

MARGIN = 6.0
LEARNING = dict(
    env="mpe/simple_spread",
    action_space="continuous",
    seed=0,
    total_steps=400_000,
    n_envs=20,
    rollout_len=200,
    hidden=(64, 64),
    eval_interval=0,
    eval_episodes=256,
    log_interval=25,
    progress=False,
)


# (name, keys beyond LEARNING); clip_happo runs by default, the others with -m slow
DEFAULT_RUNS = ("clip_happo",)
RUNS = {
    "clip_happo": dict(algo="clip_happo"),
    "happo": dict(algo="happo"),
    "mappo": dict(algo="mappo"),
    "ippo": dict(algo="ippo"),
    "clip_hatrpo": dict(algo="clip_hatrpo"),
    "hatrpo": dict(algo="hatrpo"),
    "coppo": dict(algo="coppo"),
    "clip_happo_shared": dict(algo="clip_happo", share_actor=True),
}


@pytest.mark.learning
@pytest.mark.parametrize(
    "name",
    [pytest.param(name, marks=() if name in DEFAULT_RUNS else pytest.mark.slow) for name in RUNS],
)
def test_improves_on_simple_spread(name, tmp_path):
    config = build(TrainConfig, dict(LEARNING, **RUNS[name], out=str(tmp_path / "run")))
    summary = train(config)
    initial = summary["initial_eval_return"][0]
    final = summary["final_eval_return"][0]
    assert final - initial >= MARGIN, (
        f"{name}: eval return {initial:.2f} -> {final:.2f} "
        f"(improvement {final - initial:.2f} < margin {MARGIN})"
    )
