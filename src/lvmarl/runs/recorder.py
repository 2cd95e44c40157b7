"""What a run leaves in its folder while it trains, beside ``metrics.csv``: a checkpoint when
the loop asks for one, and ``summary.json`` with each checkpoint and at the end.

A checkpoint that cannot be written (a full disk) keeps the previous ones and the run goes on;
``summary.json`` says why in ``checkpoint_error``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from lvmarl.config.engine import to_dict
from lvmarl.config.train import TrainConfig
from lvmarl.logging.metrics import MetricsWriter, write_json
from lvmarl.logging.progress import Progress
from lvmarl.runs.checkpoint import Checkpoints, config_digest
from lvmarl.runs.summary import run_summary

if TYPE_CHECKING:
    from lvmarl.runs.resume import Resume
    from lvmarl.training.backends import Backend
    from lvmarl.training.bookkeeping import Book


class RunRecorder:
    """The checkpoints and ``summary.json`` of one segment of a run (from its start or its
    resume to its end). ``train_seconds`` is the segment's training time so far."""

    def __init__(
        self,
        config: TrainConfig,
        out: Path,
        seeds: list[int],
        backend: Backend,
        checkpoints: Checkpoints,
        writer: MetricsWriter,
        progress: Progress,
        resume: Resume | None,
        segment: dict[str, Any],
    ):
        self.config, self.out, self.seeds = config, out, seeds
        self.backend, self.checkpoints, self.writer = backend, checkpoints, writer
        self.progress, self.resume, self.segment = progress, resume, segment
        self.train_seconds = 0.0
        self.last_checkpoint = (
            resume.step if resume is not None and resume.meta is not None else None
        )
        self.checkpoint_failed: str | None = None
        self._warned_unsaved = False  # the environments cannot be saved (said once)

    def save(self, book: Book, complete: bool, signal_number: int | None) -> None:
        """A checkpoint at ``book.iteration`` (none if one is there already), then
        ``summary.json`` as "running"."""
        if self.last_checkpoint == book.iteration:
            return
        self._close_segment(book)
        self.writer.sync()
        document = dict(
            book.to_meta(),
            segments=[*book.segments, self.segment],
            config_digest=config_digest(self.config),
            config=to_dict(self.config),
            backend=self.backend.kind,
            metrics_bytes=self.writer.size,
            metrics_sha256=self.writer.sha256(),
            complete=complete,
        )
        items, notes = self.backend.checkpoint_items()
        document.update(notes)
        unsaved = notes.get("environments", {}).get("reason")
        if unsaved is not None and not self._warned_unsaved:
            self._warned_unsaved = True
            self.progress.write(
                f"lvmarl: warning: the environments cannot be saved ({unsaved}); a run resumed "
                "from these checkpoints starts fresh episodes"
            )
        try:
            self.checkpoints.save(
                book.iteration, self.backend.state(), document, items, self.backend.format_version
            )
        except OSError as error:  # a full disk: keep the previous checkpoints and go on
            self.checkpoint_failed = f"{type(error).__name__}: {error}"
            self.progress.write(
                f"lvmarl: the checkpoint at iteration {book.iteration} could not be written "
                f"({self.checkpoint_failed}); the previous ones are kept"
            )
            return
        self.last_checkpoint = book.iteration
        self.checkpoint_failed = None
        self.write_summary(book, "running", signal_number)

    def write_summary(
        self, book: Book, status: str, signal_number: int | None, pruned: str | None = None
    ) -> dict[str, Any]:
        """Write ``summary.json`` with ``status`` (and why the run was ``pruned``)."""
        self._close_segment(book)
        last = self.last_checkpoint
        summary = run_summary(
            self.config,
            self.seeds,
            book,
            self.segment,
            status,
            signal_number,
            None if last is None else self.checkpoints.path(last),
            self.checkpoint_failed,
            self.backend.seconds,
            self.resume,
        )
        if status == "pruned":
            summary["pruned"] = pruned
        write_json(self.out / "summary.json", summary)
        return summary

    def _close_segment(self, book: Book) -> None:
        self.segment.update(end_iteration=book.iteration, wall_seconds=round(self.train_seconds, 3))
