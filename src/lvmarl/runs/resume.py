"""Resuming a run: which checkpoint it goes on from, checked before anything is written
(``prepare_resume``), and the state, meta and environments restored from it
(docs/checkpoints.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lvmarl.config.train import TrainConfig, with_task
from lvmarl.envs.host import is_host
from lvmarl.logging.metrics import metrics_prefix_ok
from lvmarl.runs.checkpoint import CheckpointError, Checkpoints, config_digest
from lvmarl.training.backends import state_shapes
from lvmarl.training.learner import Learner
from lvmarl.training.seeds import seed_keys


@dataclass
class Resume:
    """A checked point to continue a run from (``prepare_resume``).

    step: the checkpoint's iteration (0 and no state: the run had none, it starts again);
    state / meta: the restored state and the checkpoint's meta; discard: newer checkpoints, to
    be removed when the run goes on (an older one was chosen). A host task's environments:
    ``environments``, the checkpoint's saved states (``HostBackend.checkpoint_items``), or
    None with ``fresh_episodes`` saying why the resumed run starts fresh episodes instead.
    """

    run_dir: Path
    step: int = 0
    state: Any = None
    meta: dict[str, Any] | None = None
    discard: list[int] = field(default_factory=list)
    environments: dict[str, np.ndarray] | None = None
    fresh_episodes: str | None = None


def restore_checkpoint(
    checkpoints: Checkpoints, step: int, target: Any, digest: str
) -> tuple[Any, dict[str, Any]]:
    """``checkpoints.restore``; a refusal names the next older checkpoint, if there is one."""
    return _or_older(checkpoints, step, lambda: checkpoints.restore(step, target, digest))


def _or_older(checkpoints: Checkpoints, step: int, read: Any) -> Any:
    """``read()``; a refusal names the checkpoint older than ``step``, if there is one."""
    try:
        return read()
    except CheckpointError as error:
        older = [s for s in checkpoints.steps() if s < step]
        if not older:
            raise
        raise CheckpointError(f"{error}; try an older one with checkpoint={older[-1]}") from None


def _saved_environments(
    checkpoints: Checkpoints, step: int, meta: dict[str, Any]
) -> tuple[dict[str, np.ndarray] | None, str | None]:
    """A host checkpoint's environments, or None and why there are none."""
    if meta["format_version"] < 2:
        version = meta["format_version"]
        return None, f"checkpoint {step} has format version {version}, without environments"
    record = meta.get("environments", {})
    if not record.get("saved"):
        return None, f"the environments could not be saved ({record.get('reason')})"
    item = _or_older(
        checkpoints, step, lambda: checkpoints.restore_item(step, "environments", meta)
    )
    return item, None


def _finished_without_checkpoints(run_dir: Path) -> bool:
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and summary.get("status", "finished") != "interrupted"


def prepare_resume(
    config: TrainConfig, task: Any, run_dir: str | Path, checkpoint: int | None = None
) -> Resume:
    """Check that the run in ``run_dir`` can go on from its latest checkpoint (or from
    ``checkpoint``, an iteration); raises ``CheckpointError`` (one line) and changes nothing
    otherwise. A run without any checkpoint (stopped before its first) starts again."""
    run_dir = Path(run_dir)
    # the configuration as the run resolved it (the task's own action space and time limit)
    config = with_task(config, task)
    checkpoints = Checkpoints(run_dir, writable=False)
    try:
        steps = checkpoints.steps()
        if not steps:
            if checkpoint is not None:
                raise CheckpointError(f"run folder {str(run_dir)!r} has no checkpoint")
            if _finished_without_checkpoints(run_dir):
                raise CheckpointError(
                    f"run {str(run_dir)!r} ended without checkpoints; nothing to resume"
                )
            return Resume(run_dir)
        step = steps[-1] if checkpoint is None else checkpoint
        if step not in steps:
            raise CheckpointError(
                f"no checkpoint {step} in {str(checkpoints.directory)!r}; "
                f"valid choices: {', '.join(map(str, steps))}"
            )
        learner = Learner(config, task)
        target = state_shapes(learner, task, seed_keys(config))
        state, meta = restore_checkpoint(checkpoints, step, target, config_digest(config))
        environments, fresh = None, None
        if is_host(task):
            environments, fresh = _saved_environments(checkpoints, step, meta)
    finally:
        checkpoints.close()
    if not metrics_prefix_ok(
        run_dir / "metrics.csv", meta["metrics_bytes"], meta["metrics_sha256"]
    ):
        raise CheckpointError(
            f"{str(run_dir / 'metrics.csv')!r} does not hold the rows checkpoint {step} covers "
            "(it was changed or truncated)"
        )
    if meta.get("complete"):
        raise CheckpointError(
            f"run {str(run_dir)!r} is complete at checkpoint {step} "
            f"({meta['iteration']} of {config.iterations} iterations); nothing to resume"
        )
    discard = [s for s in steps if s > step]
    return Resume(run_dir, step, state, meta, discard, environments, fresh)
