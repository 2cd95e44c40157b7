"""The PRNG keys of a run: one per seed for its learner and rollout states, and those of each
evaluation, drawn from the run's first seed and the evaluation's index."""

from __future__ import annotations

import jax

from lvmarl.config.train import TrainConfig

# What the evaluation key adds to the run's first seed, so that it never equals a seed's key.
EVAL_KEY_OFFSET = 1_000_003


def seed_ids(config: TrainConfig) -> list[int]:
    """The seeds the run trains: ``seed``, ``seed + 1``, ... (``seeds`` of them)."""
    return [config.seed + i for i in range(config.seeds)]


def seed_keys(config: TrainConfig) -> jax.Array:
    """The PRNG keys [S, 2] every seed's learner and rollout states start from."""
    return jax.numpy.stack([jax.random.PRNGKey(s) for s in seed_ids(config)])


def eval_base_key(config: TrainConfig) -> jax.Array:
    """The key every evaluation of the run is drawn from (with its evaluation index)."""
    return jax.random.PRNGKey(config.seed + EVAL_KEY_OFFSET)


def eval_keys(config: TrainConfig, index: int) -> jax.Array:
    """The keys [S, 2] of evaluation ``index`` (the iteration it follows; 0 before training)."""
    return jax.random.split(jax.random.fold_in(eval_base_key(config), index), config.seeds)
