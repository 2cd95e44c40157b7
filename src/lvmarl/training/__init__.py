"""Training: the learner (one update of a trajectory), a JAX task's compiled training program,
the actors' and the critics' training at once on two threads (``overlap.py``), the loop, its
two backends (JAX and host tasks), the seeds' keys and the NaN guard."""
