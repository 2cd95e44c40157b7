"""Running a sweep: each attempt at a run is ``python -m lvmarl.cli train ...`` in a subprocess
of its own, here (``backend=local``) or in a Ray task (``backend=ray``), so that a crash of one
run never stops the others. The index ``DIR/sweep.json`` is rewritten whenever a run changes.

SIGINT or SIGTERM stops the sweep: no run is started after it, the runs under way get the
signal (each finishes its chunk, writes a checkpoint and exits as interrupted), and the sweep
exits with 128 + the signal once they have. Started again, the sweep resumes them.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lvmarl
from lvmarl.config.engine import ConfigError
from lvmarl.logging.metrics import write_json
from lvmarl.sweep.plan import Run, Sweep, reproduction
from lvmarl.sweep.runs import (
    FAILED,
    FINISHED,
    INTERRUPTED,
    PENDING,
    RUNNING,
    last_error_line,
    outcome,
    train_args,
)

INDEX_FORMAT = "lvmarl-sweep"
INDEX_VERSION = 1
# Seconds between looks at the runs under way.
POLL_SECONDS = 0.2


def log_path(sweep: Sweep, run: Run) -> Path:
    """Where the output of every attempt at ``run`` is appended."""
    return sweep.logs / f"{run.name}.log"


def _open_log(log: Path, args: list[str], attempt: int) -> tuple[Any, int]:
    log.parent.mkdir(parents=True, exist_ok=True)
    file = log.open("ab")
    file.write(f"== attempt {attempt}: lvmarl {' '.join(args)}\n".encode())
    file.flush()
    return file, file.tell()


def attempt(
    args: list[str], log: str, attempt_number: int, env: dict[str, str] | None = None
) -> tuple[int, str | None]:
    """Run ``lvmarl <args>`` with this process's Python, its output appended to ``log`` and
    ``env`` added to its environment; the exit code and the last error line. SIGINT or a
    cancellation (KeyboardInterrupt) is passed on to the run, which then checkpoints and
    exits. The body of a Ray task."""
    file, start = _open_log(Path(log), args, attempt_number)
    with file:
        process = subprocess.Popen(
            [sys.executable, "-m", "lvmarl.cli", *args],
            stdout=file,
            stderr=subprocess.STDOUT,
            env=None if env is None else {**os.environ, **env},
        )
        try:
            code = process.wait()
        except KeyboardInterrupt:
            process.send_signal(signal.SIGINT)
            code = process.wait()
    return code, None if code == 0 else last_error_line(Path(log), start)


# -- backends ------------------------------------------------------------------------------------


def python_path() -> str:
    """``PYTHONPATH`` for runs on this machine: the folder this process imported lvmarl from
    first, so that the runs train with the same code wherever it was imported from."""
    source = str(Path(lvmarl.__file__).resolve().parents[1])
    path = os.environ.get("PYTHONPATH")
    return source if not path else f"{source}{os.pathsep}{path}"


class LocalBackend:
    """Each attempt a subprocess of this process, in a session of its own (a Ctrl-C reaches the
    sweep only, which passes it on once)."""

    def __init__(self) -> None:
        self._running: dict[str, tuple[subprocess.Popen, Any, int, Path]] = {}
        self._env = dict(os.environ, PYTHONPATH=python_path())

    def start(
        self, run: Run, args: list[str], log: Path, env: dict[str, str] | None = None
    ) -> None:
        """Start an attempt at ``run`` (its ``name`` and ``attempts`` are read), ``env`` added
        to its environment."""
        file, start = _open_log(log, args, run.attempts)
        process = subprocess.Popen(
            [sys.executable, "-m", "lvmarl.cli", *args],
            stdout=file,
            stderr=subprocess.STDOUT,
            env={**self._env, **(env or {})},
            start_new_session=True,
        )
        self._running[run.name] = (process, file, start, log)

    def finished(self, timeout: float) -> list[tuple[str, int | None, str | None]]:
        """The runs whose attempt ended: (name, exit code, last error line)."""
        deadline = time.monotonic() + timeout
        while True:
            done = []
            for name, (process, file, start, log) in list(self._running.items()):
                code = process.poll()
                if code is None:
                    continue
                file.close()
                del self._running[name]
                done.append((name, code, None if code == 0 else last_error_line(log, start)))
            if done or time.monotonic() >= deadline:
                return done
            time.sleep(min(POLL_SECONDS, max(0.0, deadline - time.monotonic())))

    def interrupt(self, signum: int) -> None:
        for process, *_ in self._running.values():
            if process.poll() is None:
                process.send_signal(signum)

    def close(self) -> None:
        pass


class RayBackend:
    """Each attempt a Ray task running ``attempt`` on some node, whose result folder and log are
    on a filesystem that every node and this process see."""

    def __init__(self, address: str, cpus: float, gpus: float) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "backend=ray needs Ray; install it with: pip install 'lvmarl[ray]'"
            ) from None
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            # a local instance's runs use this machine's lvmarl, as backend=local's do; a
            # cluster's nodes use their own installation
            runtime_env = None if address else {"env_vars": {"PYTHONPATH": python_path()}}
            try:
                ray.init(
                    address=address or None,
                    runtime_env=runtime_env,
                    log_to_driver=False,
                    include_dashboard=False,
                )
            except (ConnectionError, RuntimeError, ValueError) as error:
                where = f"the cluster at {address!r}" if address else "a local Ray instance"
                first = str(error).strip().splitlines()[0] if str(error).strip() else ""
                raise ConfigError(f"backend=ray: cannot start or reach {where}: {first}") from None
        # no retries by Ray: a lost attempt is the sweep's to retry, as resume= or afresh
        self._task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(attempt)
        self._running: dict[Any, str] = {}

    def start(
        self, run: Run, args: list[str], log: Path, env: dict[str, str] | None = None
    ) -> None:
        self._running[self._task.remote(args, str(log), run.attempts, env)] = run.name

    def finished(self, timeout: float) -> list[tuple[str, int | None, str | None]]:
        if not self._running:
            return []
        ready, _ = self._ray.wait(list(self._running), num_returns=1, timeout=timeout)
        done = []
        for ref in ready:
            name = self._running.pop(ref)
            try:
                code, error = self._ray.get(ref)
            except self._ray.exceptions.RayError as lost:
                first = str(lost).strip().splitlines()[0] if str(lost).strip() else ""
                code, error = None, f"ray: {type(lost).__name__}: {first}"[:300]
            done.append((name, code, error))
        return done

    def interrupt(self, signum: int) -> None:
        # a running task gets a KeyboardInterrupt, which attempt() passes on as SIGINT
        for ref in self._running:
            self._ray.cancel(ref)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def make_backend(sweep: Sweep) -> LocalBackend | RayBackend:
    """The backend ``sweep.options`` asks for; Ray missing is a ``ConfigError``."""
    options = sweep.options
    if options.backend == "ray":
        return RayBackend(options.address, options.cpus, options.gpus)
    return LocalBackend()


# -- the index -----------------------------------------------------------------------------------


def write_index(sweep: Sweep, status: str) -> None:
    """Rewrite ``DIR/sweep.json`` (atomically)."""
    counts: dict[str, int] = {}
    for run in sweep.runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    write_json(
        sweep.out / "sweep.json",
        {
            "format": INDEX_FORMAT,
            "format_version": INDEX_VERSION,
            "lvmarl_version": lvmarl.__version__,
            "status": status,
            "updated": _dt.datetime.now().isoformat(timespec="seconds"),
            "out": str(sweep.out),
            "backend": sweep.options.backend,
            "workers": sweep.options.workers,
            "retries": sweep.options.retries,
            "grid": sweep.grid,
            "fixed": sweep.fixed,
            "counts": counts,
            "runs": [
                {
                    "name": run.name,
                    "keys": run.keys,
                    "status": run.status,
                    "attempts": run.attempts,
                    "exit_code": run.exit_code,
                    "path": str(run.path),
                    "log": str(log_path(sweep, run)),
                    "error": run.error,
                }
                for run in sweep.runs
            ],
        },
    )


def _previous_runs(sweep: Sweep) -> dict[str, tuple[int, int | None]]:
    """(attempts, exit code) of each run in the index of an earlier sweep in the folder."""
    try:
        index = json.loads((sweep.out / "sweep.json").read_text())
        return {r["name"]: (int(r["attempts"]), r["exit_code"]) for r in index.get("runs", [])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def write_reproduction(sweep: Sweep) -> None:
    """Write ``DIR/sweep.yaml``: ``lvmarl sweep file=DIR/sweep.yaml`` runs this sweep again."""
    import yaml

    (sweep.out / "sweep.yaml").write_text(yaml.safe_dump(reproduction(sweep), sort_keys=False))


# -- the loop ------------------------------------------------------------------------------------


class Signals:
    """While active, SIGINT and SIGTERM are recorded (in ``received``) instead of stopping."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Signals:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.received.append(signum)

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def run_sweep(
    sweep: Sweep,
    backend: LocalBackend | RayBackend | None = None,
    say: Callable[[str], None] = print,
) -> int:
    """Run every run of ``sweep`` that is not finished (see the module docstring) on
    ``backend`` (default: ``make_backend(sweep)``), and close it; the exit code: 0 when every
    run finished, 1 when one did not (failed or interrupted), 128 + the signal when the sweep
    was interrupted."""
    options = sweep.options
    backend = backend if backend is not None else make_backend(sweep)
    sweep.out.mkdir(parents=True, exist_ok=True)
    write_reproduction(sweep)
    # attempts add up over the sweeps of one folder
    for name, (attempts, code) in _previous_runs(sweep).items():
        run = next((r for r in sweep.runs if r.name == name), None)
        if run is not None:
            run.attempts, run.exit_code = attempts, code
    # a failed run here is one whose seeds all stopped: training it again would do the same
    todo = [run for run in sweep.runs if run.status in (PENDING, INTERRUPTED)]
    say(
        f"sweep of {len(sweep.runs)} run(s) in {sweep.out}: "
        f"{sum(r.status == FINISHED for r in sweep.runs)} finished already, "
        f"{len(todo)} to run ({options.workers} at once, backend {options.backend})"
    )
    by_name = {run.name: run for run in sweep.runs}
    tries = {run.name: 0 for run in sweep.runs}
    queue = list(todo)
    active: set[str] = set()
    forwarded = 0
    write_index(sweep, RUNNING)
    try:
        with Signals() as signals:
            while queue or active:
                while queue and len(active) < options.workers and not signals.received:
                    run = queue.pop(0)
                    args = train_args(run.args, run.path)
                    run.attempts += 1
                    tries[run.name] += 1
                    run.status, run.error, run.exit_code = RUNNING, None, None
                    backend.start(run, args, log_path(sweep, run))
                    active.add(run.name)
                    say(f"start {run.name} (attempt {run.attempts}): lvmarl {' '.join(args)}")
                    write_index(sweep, RUNNING)
                while forwarded < len(signals.received):
                    signum = signals.received[forwarded]
                    forwarded += 1
                    say(
                        f"lvmarl sweep: {signal.Signals(signum).name}: no new runs; passing it to "
                        f"the {len(active)} under way (they write a checkpoint and stop)"
                    )
                    backend.interrupt(signum)
                for name, code, error in backend.finished(POLL_SECONDS):
                    run = by_name[name]
                    active.discard(name)
                    state, note, final = outcome(run.path, code)
                    if signals.received and state == FAILED and not final:
                        # ended after the sweep passed on a signal (a cancelled Ray task has
                        # no exit code): the next sweep looks at its folder again
                        state = INTERRUPTED
                    # an interrupted run's last line says how to resume it: no error
                    error = note or (error if state == FAILED else None)
                    run.status, run.exit_code, run.error = state, code, error
                    retry = (
                        state == FAILED
                        and not final
                        and tries[name] <= options.retries
                        and not signals.received
                    )
                    if retry:
                        queue.append(run)
                    say(
                        f"{state} {name} (attempt {run.attempts}, exit code {code})"
                        + (f": {run.error}" if run.error else "")
                        + ("; it will be tried again" if retry else "")
                    )
                    write_index(sweep, RUNNING)
    finally:
        backend.close()
    received = signals.received
    final_status = (
        INTERRUPTED
        if received or any(r.status == INTERRUPTED for r in sweep.runs)
        else FAILED
        if any(r.status != FINISHED for r in sweep.runs)
        else FINISHED
    )
    write_index(sweep, final_status)
    for line in table(sweep):
        say(line)
    if received:
        return 128 + received[0]
    return 0 if final_status == FINISHED else 1


def table(sweep: Sweep) -> list[str]:
    """One line per run: name, status, attempts, exit code, error (the sweep's last words)."""
    width = max([len(r.name) for r in sweep.runs] + [3])
    lines = [f"{'run':{width}s}  {'status':11s}  attempts  exit  error"]
    for run in sweep.runs:
        code = "-" if run.exit_code is None else str(run.exit_code)
        lines.append(
            f"{run.name:{width}s}  {run.status:11s}  {run.attempts:8d}  {code:>4s}  "
            f"{run.error or ''}".rstrip()
        )
    counts = {s: sum(r.status == s for r in sweep.runs) for s in (FINISHED, FAILED, INTERRUPTED)}
    lines.append(
        f"{counts[FINISHED]} finished, {counts[FAILED]} failed, {counts[INTERRUPTED]} "
        f"interrupted of {len(sweep.runs)}; index: {sweep.out / 'sweep.json'}"
    )
    return lines
