"""Training: the learner (one update of a trajectory), a JAX task's compiled training program,
the loop, its two backends (JAX and host tasks), the seeds' keys and the NaN guard."""
