"""lvmarl: low-variance sequential-update trust-region multi-agent reinforcement learning in JAX."""

__version__ = "0.1.0"
