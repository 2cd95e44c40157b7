"""The training loop: configuration, state, rollout, the compiled iteration and the host loop."""
