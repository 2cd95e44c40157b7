"""``summary.json``: what a run did, written with every checkpoint ("running") and when it
ends ("finished", "interrupted", "stopped" or "pruned")."""

from __future__ import annotations

import platform
import signal
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from lvmarl import __version__
from lvmarl.config.engine import to_dict
from lvmarl.config.train import TrainConfig

if TYPE_CHECKING:
    from lvmarl.runs.resume import Resume
    from lvmarl.training.bookkeeping import Book


def run_summary(
    config: TrainConfig,
    seeds: list[int],
    book: Book,
    segment: dict[str, Any],
    status: str,
    signal_number: int | None,
    checkpoint: Path | None,
    checkpoint_error: str | None,
    timing: dict[str, float],
    resume: Resume | None,
) -> dict[str, Any]:
    """summary.json: "running" (written with every checkpoint), "finished", "interrupted",
    "stopped" or "pruned"."""
    batch = config.batch_size
    segments = [*book.segments, segment]
    stopped = {e["index"]: e for e in book.stopped}
    seed_status = []
    for s, seed in enumerate(seeds):
        if s in stopped:
            entry = stopped[s]
            seed_status.append(
                {
                    "seed": seed,
                    "status": "stopped",
                    "iteration": entry["iteration"],
                    "reason": entry["reason"],
                }
            )
        else:
            state = "finished" if status in ("finished", "stopped") else status
            seed_status.append({"seed": seed, "status": state, "iteration": book.iteration})
    final = [r for r in book.eval_return if r is not None]
    wall = segment["wall_seconds"]
    steps = (book.iteration - segment["start_iteration"]) * batch * (len(seeds) - len(stopped))
    return {
        "algo": config.algo,
        "env": config.env,
        "seeds": seeds,
        "status": status,
        "signal": signal.Signals(signal_number).name if signal_number else None,
        "seed_status": seed_status,
        "env_steps": book.iteration * batch,
        "iterations": book.iteration,
        "wall_seconds": wall,
        "compile_seconds": segment["compile_seconds"],
        "sps": round(steps / max(wall, 1e-9), 1),
        "total_wall_seconds": round(sum(s["wall_seconds"] for s in segments), 3),
        "resumed_from": None
        if resume is None or resume.meta is None
        else {
            "iteration": resume.step,
            "checkpoint": str(resume.run_dir / "checkpoints" / str(resume.step)),
            # a host task's environments: the checkpoint's, or fresh episodes (and why)
            "environments": "fresh episodes" if resume.fresh_episodes else "restored",
            "fresh_episodes_reason": resume.fresh_episodes,
        },
        "segments": segments,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "checkpoint_error": checkpoint_error,
        "timing_seconds": {k: round(v, 3) for k, v in timing.items()},
        "initial_eval_return": book.initial_eval,
        "final_eval_return": book.eval_return,
        "final_eval_return_mean": float(np.mean(final)) if final else None,
        "eval_history": book.eval_history,
        **{f"initial_{name}": values for name, values in book.initial_extras.items()},
        **{f"final_{name}": values for name, values in book.eval_extras.items()},
        "config": to_dict(config),
        "versions": {
            "lvmarl": __version__,
            "jax": jax.__version__,
            "python": platform.python_version(),
            "backend": jax.default_backend(),
        },
    }
