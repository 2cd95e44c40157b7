"""Rollouts: the JAX rollout compiled with the update, and the host rollout with its vector
of environments."""
