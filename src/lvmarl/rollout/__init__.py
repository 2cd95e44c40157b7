"""Acting in environments: the learner's policies acting (``acting``), the JAX rollout and
evaluation compiled with the update, and the host rollout and evaluation with their vector of
environments."""
