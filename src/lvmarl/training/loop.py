"""``lvmarl train``'s loop: build the backend, then run chunks of iterations for all seeds at
once; after each, the NaN guard, the evaluation, the ``metrics.csv`` rows and, when due, a
checkpoint (docs/checkpoints.md).

The pieces live beside it: the backends (``backends.py``: a JAX task's chunk is compiled
programs, a host task's is stepped from Python into the same update), the NaN guard
(``nan_guard.py``), the records kept across chunks (``bookkeeping.py``), and in ``runs/`` the
run folder, resume, signals, checkpoints and ``summary.json``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from lvmarl.algorithms.metrics import UpdateMetrics
from lvmarl.config.engine import save_yaml, to_dict
from lvmarl.config.train import TrainConfig, make_config, make_task, with_task
from lvmarl.envs import Task
from lvmarl.envs.host import is_host
from lvmarl.logging.loggers import Loggers
from lvmarl.logging.metrics import MetricsWriter, logger_tags
from lvmarl.logging.progress import Progress
from lvmarl.runs import compile_cache, program_store
from lvmarl.runs.checkpoint import Checkpoints
from lvmarl.runs.recorder import RunRecorder
from lvmarl.runs.resume import Resume
from lvmarl.runs.run_folder import prepare_out_dir
from lvmarl.runs.signals import Interrupts
from lvmarl.training.backends import Backend, HostBackend, JaxBackend
from lvmarl.training.bookkeeping import Book
from lvmarl.training.learner import Learner
from lvmarl.training.nan_guard import check_seeds
from lvmarl.training.seeds import eval_base_key, seed_ids, seed_keys


def train(
    config: TrainConfig | Mapping[str, Any],
    out: Path | None = None,
    task: Task | None = None,
    resume: Resume | None = None,
    *,
    store_programs: bool = False,
    on_evaluation: Callable[[dict[str, Any]], str | None] | None = None,
) -> dict[str, Any]:
    """Train ``config.seeds`` seeds and write ``config.yaml``, ``metrics.csv``,
    ``summary.json`` and ``checkpoints/``; with ``resume`` (``prepare_resume``), continue the
    run in ``resume.run_dir`` instead. ``config`` may also be the keys to build one with, as in
    ``train({"algo": "clip_happo", "env": "mpe/simple_reference"})``: the presets apply exactly
    as on the command line (``make_config``).

    Returns the summary; its ``status`` is "finished", "interrupted" (SIGINT or SIGTERM; the
    signal is in ``signal``), "stopped" (every seed stopped on non-finite numbers) or "pruned"
    (``on_evaluation`` stopped it; the reason is in ``pruned``). The folder is created only
    after the task and algorithm are built.

    ``on_evaluation`` is called with each evaluation after training starts (the
    ``eval_history`` entry: iteration, env_steps, a value per seed of eval_return and of any
    other evaluation column); a string it returns stops the run after that chunk (its
    checkpoint written) as "pruned", for that reason (``lvmarl tune``'s pruning).

    ``store_programs`` keeps the traced programs of a built-in task between runs
    (runs/program_store.py; ``lvmarl train`` does): a second run of the same configuration
    then skips tracing too. It takes ``task`` to be the one ``config.env`` names; leave it off
    in code that patches lvmarl's functions or passes a task of its own.
    """
    if not isinstance(config, TrainConfig):
        config = make_config(config)
    task = task if task is not None else make_task(config)
    cache_folder = compile_cache.configure(config.compile_cache)
    config = with_task(config, task)
    learner = Learner(config, task)
    if store_programs:
        learner.programs = program_store.store_for(config, cache_folder)
    if resume is not None:
        out = resume.run_dir
    else:
        if out is None:
            config, out = prepare_out_dir(config)
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(config, out / "config.yaml")

    chunk_sizes = _chunks(config.iterations, config.log_interval)
    with Interrupts() as interrupts:
        compile_start = time.perf_counter()
        backend = _make_backend(learner, task, chunk_sizes, resume)
        compile_seconds = time.perf_counter() - compile_start
        try:
            return _train_loop(
                config,
                out,
                backend,
                chunk_sizes,
                compile_seconds,
                resume,
                interrupts,
                on_evaluation,
            )
        finally:
            backend.close()


def _make_backend(
    learner: Learner, task: Task, chunk_sizes: list[int], resume: Resume | None
) -> Backend:
    """The task's backend, compiled, at the resumed state if there is one."""
    config, keys = learner.config, seed_keys(learner.config)
    backend: JaxBackend | HostBackend
    if is_host(task):
        start = resume.step if resume is not None else 0
        backend = HostBackend(learner, task, seed_ids(config), keys, start)
    else:
        backend = JaxBackend(learner, keys, chunk_sizes, eval_base_key(config))
    if resume is not None and resume.state is not None:
        backend.load(resume.state)
        if isinstance(backend, HostBackend):
            backend.resume_environments(resume.environments)
    return backend


def _train_loop(
    config: TrainConfig,
    out: Path,
    backend: Backend,
    chunk_sizes: list[int],
    compile_seconds: float,
    resume: Resume | None,
    interrupts: Interrupts,
    on_evaluation: Callable[[dict[str, Any]], str | None] | None = None,
) -> dict[str, Any]:
    seeds, batch = seed_ids(config), config.batch_size
    meta = resume.meta if resume is not None else None
    checkpoints = Checkpoints(out, keep=config.keep_checkpoints)
    for step in resume.discard if resume is not None else []:
        checkpoints.delete(step)
    if meta is not None:
        book = Book.from_meta(meta)
        writer = MetricsWriter.resume(
            out / "metrics.csv", meta["metrics_bytes"], meta["metrics_sha256"]
        )
    else:
        book = Book.start(backend.evaluate(0), backend.eval_extras)
        (out / "metrics.csv").unlink(missing_ok=True)
        writer = MetricsWriter(out / "metrics.csv")
    # a resumed run logs on into the same TensorBoard folders and as new offline W&B runs
    loggers = Loggers(config.logger, out, to_dict(config))
    progress = Progress(
        config.iterations * batch,
        config.progress,
        f"{config.algo} {config.env}",
        initial=book.iteration * batch,
    )
    segment = {
        "start_iteration": book.iteration,
        "end_iteration": book.iteration,
        "wall_seconds": 0.0,
        "compile_seconds": round(compile_seconds, 3),
    }
    record = RunRecorder(
        config, out, seeds, backend, checkpoints, writer, progress, resume, segment
    )
    _say_start(progress, config, book, compile_seconds, resume)

    stopped = book.stopped_mask(len(seeds))
    pruned: str | None = None
    next_eval = _next_multiple(book.iteration, config.eval_interval)
    next_checkpoint = _next_multiple(book.iteration, config.checkpoint_interval)
    try:
        for index in range(book.chunk, len(chunk_sizes)):
            if interrupts.signal is not None:
                break
            # one chunk for every running seed; the NaN guard stops those that diverged
            size = chunk_sizes[index]
            previous = backend.state()
            start = time.perf_counter()
            metrics = backend.run(size)
            book.iteration += size
            book.chunk = index + 1
            running = ~stopped
            found = check_seeds(
                metrics, backend.finite(), running, seeds, book.iteration - size, book.iteration
            )
            for entry, message in found:
                book.stopped.append(entry)
                progress.write(message)
            stopped = book.stopped_mask(len(seeds))
            if stopped.any():
                backend.hold(stopped, previous)
            del previous
            record.train_seconds += time.perf_counter() - start

            # the evaluation, when due (and after the last iteration)
            iteration = book.iteration
            evaluated = iteration >= next_eval or iteration == config.iterations
            if evaluated:
                returns = backend.evaluate(iteration)
                entry = book.record_evaluation(
                    iteration * batch, returns, backend.eval_extras, stopped
                )
                next_eval = _next_multiple(iteration, config.eval_interval)
                if on_evaluation is not None and iteration < config.iterations:
                    pruned = on_evaluation(entry)
                    if pruned is not None:
                        progress.write(f"lvmarl: {pruned}")

            # metrics.csv, the loggers and the progress bar
            rows = book.rows(metrics, seeds, stopped, evaluated)
            writer.write(rows)
            # the columns are the same for every seed: seed 0's name them
            loggers.write(rows, logger_tags(jax.tree.map(lambda v: v[0], metrics)))
            _show_progress(progress, size * batch, metrics, book, ~stopped, evaluated)

            finishing = stopped.all() or pruned is not None
            if (
                iteration >= next_checkpoint
                or iteration == config.iterations
                or interrupts.signal is not None
                or finishing
            ):
                record.save(book, _complete(config, book, stopped), interrupts.signal)
                next_checkpoint = _next_multiple(iteration, config.checkpoint_interval)
            if finishing:
                break
        if interrupts.signal is not None:
            # stopped during compilation, or at a chunk already saved: no new checkpoint
            record.save(book, _complete(config, book, stopped), interrupts.signal)
    finally:
        writer.close()
        loggers.close()
        progress.close()
        checkpoints.close()
    return record.write_summary(
        book, _status(config, book, stopped, pruned), interrupts.signal, pruned
    )


def _chunks(iterations: int, size: int) -> list[int]:
    """The chunk sizes of a run: ``size`` each, the last one shorter if need be."""
    sizes = [size] * (iterations // size)
    if iterations % size:
        sizes.append(iterations % size)
    return sizes


def _next_multiple(iteration: int, interval: int) -> float:
    """The first multiple of ``interval`` after ``iteration`` (never, for interval 0)."""
    return math.inf if interval == 0 else (iteration // interval + 1) * interval


def _complete(config: TrainConfig, book: Book, stopped: np.ndarray) -> bool:
    """Whether nothing is left to train: every iteration ran, or every seed stopped."""
    return bool(book.iteration == config.iterations or stopped.all())


def _status(config: TrainConfig, book: Book, stopped: np.ndarray, pruned: str | None) -> str:
    if stopped.all():
        return "stopped"
    if book.iteration == config.iterations:
        return "finished"
    return "pruned" if pruned is not None else "interrupted"


def _say_start(
    progress: Progress,
    config: TrainConfig,
    book: Book,
    compile_seconds: float,
    resume: Resume | None,
) -> None:
    """The run's first line, and the warning of a resume that starts fresh episodes."""
    head = f"{config.algo} on {config.env}: {config.seeds} seed(s), {config.iterations} "
    head += f"iterations of {config.batch_size} steps; compiled in {compile_seconds:.1f}s; "
    if resume is not None and resume.meta is not None:
        head += f"resumed at iteration {book.iteration} (checkpoint {resume.step})"
    else:
        head += f"initial eval return {np.mean(book.initial_eval):.2f}"
    progress.write(head)
    if resume is not None and resume.meta is not None and resume.fresh_episodes is not None:
        progress.write(
            f"lvmarl: warning: {resume.fresh_episodes}: the environments start fresh episodes, "
            "so the numbers from here on differ from an uninterrupted run's"
        )


def _show_progress(
    progress: Progress,
    steps: int,
    metrics: UpdateMetrics,
    book: Book,
    running: np.ndarray,
    evaluated: bool,
) -> None:
    """Advance the bar by ``steps`` and show the running seeds' latest returns and win rate."""
    train_return = metrics.scalars["train_return"]
    latest = train_return[running, -1] if running.any() else np.array([np.nan])
    latest = float(np.nanmean(latest)) if np.isfinite(latest).any() else math.nan
    shown = [r for r in book.eval_return if r is not None]
    progress.update(
        steps,
        latest,
        float(np.mean(shown)) if evaluated and shown else None,
        win_rate=_latest_win_rate(metrics, book.eval_extras if evaluated else {}, running),
    )


def _latest_win_rate(
    metrics: UpdateMetrics,
    eval_extras: Mapping[str, list[float | None]],
    running: np.ndarray,
) -> float | None:
    """The win rate the progress bar shows, over the running seeds: the evaluation's if one just
    ran, else the latest iteration's training win rate; None for tasks without wins."""
    if "eval_win_rate" in eval_extras:
        shown = [v for v in eval_extras["eval_win_rate"] if v is not None]
        return float(np.mean(shown)) if shown else None
    if "win_rate" in metrics.scalars:
        latest = np.asarray(metrics.scalars["win_rate"])[running, -1]
        latest = latest[np.isfinite(latest)]  # NaN: no episode ended in that iteration
        return float(latest.mean()) if latest.size else None
    return None
