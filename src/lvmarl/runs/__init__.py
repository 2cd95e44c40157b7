"""Run folders: checkpoints, resume, the summary, evaluation of a saved run, and the
program caches."""
