"""Running a study: Optuna asks for each trial's parameters, the trial trains as ``lvmarl
train`` in a subprocess or a Ray task (the sweep's backends), reports its evaluations to the
study from its own process (``reporter.py``), and the study is told its score, or that it was
pruned or failed. ``trials.csv``, ``best/`` and the figures are rewritten whenever a trial ends.

The storage is the only state. Each trial records its run folder, the ``lvmarl tune`` process
that owns it and that process's last heartbeat. Started again, the study keeps its ended
trials and takes up every trial left running by a process that is gone: a folder that
finished (or was pruned) is told so, one that holds a run is resumed from its checkpoint, an
empty one is trained afresh, so that no trial is lost or counted twice. A trial whose own
process is still alive (a training process that outlived a killed ``lvmarl tune``) is waited
for. The study ends with ``trials`` ended trials (finished, pruned or failed).

SIGINT or SIGTERM stops the study: no trial is started after it, the trials under way get the
signal (each finishes its chunk, writes a checkpoint and exits), and they are left running in
the study, released, for the next ``lvmarl tune`` to resume.
"""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from lvmarl.sweep.execute import POLL_SECONDS, LocalBackend, RayBackend, Signals
from lvmarl.sweep.grid import cli_token
from lvmarl.sweep.runs import read_summary, train_args
from lvmarl.tune import figures
from lvmarl.tune.objective import metric_name, score
from lvmarl.tune.outputs import ENV_STEPS, RUN_DIR, best_trial, write_best, write_trials_csv
from lvmarl.tune.plan import TunePlan, reproduction
from lvmarl.tune.reporter import PROCESS, process_name, trial_environment
from lvmarl.tune.study import REPRODUCTION, open_study

OWNER = "owner"
HEARTBEAT = "heartbeat"
ATTEMPTS = "attempts"
REASON = "reason"
# Seconds between heartbeats of the trials under way, and the age of a heartbeat after which a
# trial owned by a process on another machine is taken to be abandoned.
HEARTBEAT_SECONDS = 30.0
STALE_SECONDS = 600.0


@dataclass
class TrialRun:
    """A trial as the sweep's backends see it: ``name`` and ``attempts``."""

    number: int
    name: str
    path: Path
    params: dict[str, Any]
    attempts: int = 0


def _shown(params: dict[str, Any]) -> str:
    """``clip+value_clip=0.05 lr_decay=true``: drawn values as the command line writes them."""
    return " ".join(f"{name}={cli_token(value)}" for name, value in params.items())


def trial_name(number: int) -> str:
    return f"trial-{number:04d}"


def make_backend(plan: TunePlan) -> LocalBackend | RayBackend:
    """The backend the plan asks for; Ray missing or unreachable is a ``ConfigError``."""
    options = plan.options
    if options.backend == "ray":
        return RayBackend(options.address, options.cpus, options.gpus)
    return LocalBackend()


def _alive(name: str) -> bool | None:
    """Whether the process ``host:pid`` lives; None when it is on another host."""
    host, _, pid = str(name).rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _abandoned(trial: Any, now: float) -> bool | None:
    """Whether a running trial's owner is gone (True), is at work (False), or is gone but left
    a training process that still runs (None: wait for it)."""
    owner = trial.user_attrs.get(OWNER)
    if owner is None and now - trial.datetime_start.timestamp() < STALE_SECONDS:
        return False  # just asked by another process, which has yet to claim it
    if owner:
        alive = _alive(owner)
        if alive is None:  # another machine: trust its heartbeat
            return now - float(trial.user_attrs.get(HEARTBEAT, 0.0)) > STALE_SECONDS
        if alive:
            return False
    process = trial.user_attrs.get(PROCESS)
    if process and _alive(process):
        return None
    return True


class Tuner:
    """One ``lvmarl tune`` process at work on a study (``run_tune``)."""

    def __init__(self, plan: TunePlan, backend: Any, say: Callable[[str], None]):
        import optuna

        self.plan = plan
        self.backend = backend
        self.say = say
        self.study, self.storage = open_folder(plan)
        self.study_id = self.storage.get_study_id_from_name(plan.study)
        self.me = process_name()
        self.active: dict[str, TrialRun] = {}
        self.queue: list[TrialRun] = []
        self.tries: dict[int, int] = {}
        self.waiting: set[int] = set()
        self._states = optuna.trial.TrialState
        self._beat = time.monotonic()
        self.signals = Signals()

    # -- the storage ----------------------------------------------------------------------

    def trials(self) -> list[Any]:
        return self.study.get_trials(deepcopy=False)

    def _set(self, number: int, **attrs: Any) -> None:
        trial_id = self.storage.get_trial_id_from_study_id_trial_number(self.study_id, number)
        for key, value in attrs.items():
            self.storage.set_trial_user_attr(trial_id, key, value)

    def ended(self) -> int:
        states = (self._states.COMPLETE, self._states.PRUNED, self._states.FAIL)
        return len(self.study.get_trials(deepcopy=False, states=states))

    # -- taking up what others left -------------------------------------------------------

    def reclaim(self) -> None:
        """Take up the running trials whose owner is gone (module docstring)."""
        now = time.time()
        mine = {run.number for run in [*self.active.values(), *self.queue]}
        self.waiting = set()
        for trial in self.study.get_trials(deepcopy=False, states=(self._states.RUNNING,)):
            if trial.number in mine:
                continue
            abandoned = _abandoned(trial, now)
            if abandoned is None:
                self.waiting.add(trial.number)
            if not abandoned:
                continue
            path = Path(
                trial.user_attrs.get(RUN_DIR) or self.plan.trials_dir / trial_name(trial.number)
            )
            self._set(trial.number, **{OWNER: self.me, HEARTBEAT: now, RUN_DIR: str(path)})
            run = TrialRun(
                trial.number,
                trial_name(trial.number),
                path,
                dict(trial.params),
                int(trial.user_attrs.get(ATTEMPTS, 0)),
            )
            if not self.settle(run, None, None, taken_up=True):
                self.queue.append(run)

    # -- starting ---------------------------------------------------------------------------

    def ask(self) -> TrialRun:
        distributions = {entry.name: entry.distribution() for entry in self.plan.entries}
        trial = self.study.ask(fixed_distributions=distributions)
        path = self.plan.trials_dir / trial_name(trial.number)
        trial.set_user_attr(RUN_DIR, str(path))
        trial.set_user_attr(OWNER, self.me)
        trial.set_user_attr(HEARTBEAT, time.time())
        return TrialRun(trial.number, trial_name(trial.number), path, dict(trial.params))

    def start(self, run: TrialRun) -> None:
        args = train_args(self.plan.trial_args(run.params), run.path)
        run.attempts += 1
        self.tries[run.number] = self.tries.get(run.number, 0) + 1
        self._set(run.number, **{ATTEMPTS: run.attempts})
        env = trial_environment(self.plan.storage, self.plan.study, run.number)
        self.backend.start(run, args, self.plan.logs / f"{run.name}.log", env)
        self.active[run.name] = run
        self.say(f"start trial {run.number} (attempt {run.attempts}): {_shown(run.params)}")

    def wanted(self) -> bool:
        """Whether the study needs another trial besides those ended or under way anywhere."""
        running = len(self.study.get_trials(deepcopy=False, states=(self._states.RUNNING,)))
        return self.ended() + running < self.plan.options.trials

    # -- ending -----------------------------------------------------------------------------

    def settle(
        self, run: TrialRun, code: int | None, error: str | None, taken_up: bool = False
    ) -> bool:
        """Tell the study what the trial's folder says, after an attempt that exited with
        ``code`` (or, ``taken_up``, before any attempt of this process); whether it ended."""
        summary = read_summary(run.path)
        status = summary.get("status") if summary else None
        if status in ("finished", "pruned", "stopped"):
            self._set(run.number, **{ENV_STEPS: int(summary.get("env_steps", 0))})
        if status == "finished":
            stopped = [e for e in summary["seed_status"] if e.get("status") == "stopped"]
            value = None if stopped else self._score(summary)
            if value is None:
                reason = "; ".join(f"seed {e['seed']}: {e['reason']}" for e in stopped)
                return self._tell_failed(run, reason or "no evaluation after training")
            self.study.tell(run.number, value)
            self.say(f"finished trial {run.number}: score {value:.4g}")
            return self._told()
        if status == "pruned":
            self._set(run.number, **{REASON: summary.get("pruned", "")})
            self.study.tell(run.number, state=self._states.PRUNED)
            self.say(f"pruned trial {run.number}: {summary.get('pruned', '')}")
            return self._told()
        if status == "stopped":
            return self._tell_failed(run, "every seed stopped on non-finite numbers")
        if taken_up:
            where = "resumes" if (run.path / "config.yaml").is_file() else "starts again"
            self.say(f"trial {run.number} was left running; it {where}")
            return False
        if self.signals.received:
            # stopped by the signal passed on (a cancelled Ray task has no exit code)
            self.say(f"interrupted trial {run.number}; the next lvmarl tune resumes it")
            return False
        if self.tries.get(run.number, 0) <= self.plan.options.retries:
            self.say(f"trial {run.number} ended with exit code {code}: {error}; it is tried again")
            self.queue.append(run)
            return False
        return self._tell_failed(run, error or f"exit code {code}")

    def _score_label(self, best: Any) -> str:
        """What the score is: ``final eval_return``, ``mean of the last 3 eval_win_rate``."""
        o = self.plan.options
        metric = o.metric
        if metric == "auto":
            run_dir = best.user_attrs.get(RUN_DIR) if best else None
            summary = read_summary(Path(run_dir)) if run_dir else None
            history = (summary or {}).get("eval_history")
            metric = metric_name(metric, history[-1]) if history else "score"
        return (
            f"final {metric}" if o.objective == "final" else f"mean of the last {o.last} {metric}"
        )

    def _score(self, summary: dict[str, Any]) -> float | None:
        o = self.plan.options
        return score(summary.get("eval_history", []), o.metric, o.objective, o.last)

    def _tell_failed(self, run: TrialRun, reason: str) -> bool:
        self._set(run.number, **{REASON: reason})
        self.study.tell(run.number, state=self._states.FAIL)
        self.say(f"failed trial {run.number}: {reason}")
        return self._told()

    def _told(self) -> bool:
        write_trials_csv(self.plan, self.trials())
        return True

    def heartbeat(self) -> None:
        if time.monotonic() - self._beat < HEARTBEAT_SECONDS:
            return
        self._beat = time.monotonic()
        for run in [*self.active.values(), *self.queue]:
            self._set(run.number, **{HEARTBEAT: time.time()})

    def release(self) -> None:
        """Leave this process's unfinished trials to the next ``lvmarl tune``."""
        for run in [*self.active.values(), *self.queue]:
            self._set(run.number, **{OWNER: ""})

    # -- the loop ---------------------------------------------------------------------------

    def run(self) -> int:
        o = self.plan.options
        self.say(
            f"study {self.plan.study!r} in {self.plan.storage}: {self.ended()} of {o.trials} "
            f"trial(s) ended already ({o.workers} at once, backend {o.backend}, sampler "
            f"{o.sampler}, pruner {o.pruner})"
        )
        forwarded = 0
        try:
            with Signals() as self.signals:
                while True:
                    if not self.signals.received:
                        self.reclaim()
                    while len(self.active) < o.workers and not self.signals.received:
                        if self.queue:
                            self.start(self.queue.pop(0))
                        elif self.wanted():
                            self.start(self.ask())
                        else:
                            break
                    while forwarded < len(self.signals.received):
                        signum = self.signals.received[forwarded]
                        forwarded += 1
                        self.say(
                            f"lvmarl tune: {signal.Signals(signum).name}: no new trials; passing "
                            f"it to the {len(self.active)} under way (they write a checkpoint)"
                        )
                        self.backend.interrupt(signum)
                    for name, code, error in self.backend.finished(POLL_SECONDS):
                        self.settle(self.active.pop(name), code, error)
                    self.heartbeat()
                    if self.active or (self.queue and not self.signals.received):
                        continue
                    if self.signals.received or not (self.waiting or self.wanted()):
                        break
                    if self.waiting:
                        time.sleep(1.0)  # for a trial whose process outlived its owner
        finally:
            self.release()
            self.backend.close()
        return self.finish()

    def finish(self) -> int:
        trials = self.trials()
        write_trials_csv(self.plan, trials)
        received = self.signals.received
        lines = [f"trials: {self.plan.out / 'trials.csv'}"]
        best = best_trial(trials)
        if best is not None:
            config = write_best(self.plan, best)
            shown = _shown(best.params)
            lines.insert(0, f"best: trial {best.number}, score {best.value:.4g}: {shown}")
            lines.append(f"best configuration: {config} (lvmarl train config={config})")
        label = self._score_label(best)
        history = figures.history_figure(trials, label, self.plan.out / figures.HISTORY)
        lines.append(f"figures: {history}")
        values, note = figures.importances(self.study)
        if values:
            path = figures.importance_figure(values, note, self.plan.out / figures.IMPORTANCE)
            lines[-1] += f", {path}"
            lines.append("importance: " + ", ".join(f"{k} {v:.2f}" for k, v in values.items()))
        if note:
            lines.append(f"importance: {note}")
        ended = self.ended()
        running = len([t for t in trials if t.state == self._states.RUNNING])
        lines.insert(
            0,
            f"{ended} of {self.plan.options.trials} trial(s) ended"
            + (f", {running} left running" if running else ""),
        )
        for line in lines:
            self.say(line)
        if received:
            return 128 + received[0]
        return 0 if ended >= self.plan.options.trials and best is not None else 1


def run_tune(plan: TunePlan, backend: Any = None, say: Callable[[str], None] = print) -> int:
    """Run the study of ``plan`` on ``backend`` (default: ``make_backend(plan)``) until it has
    ``trials`` ended trials (module docstring); the exit code: 0 when it has them and a best
    trial, 1 when not, 128 + the signal when interrupted."""
    backend = backend if backend is not None else make_backend(plan)
    return Tuner(plan, backend, say).run()


def open_folder(plan: TunePlan) -> tuple[Any, Any]:
    """Create the study folder (``tune.yaml``, ``trials/``) and open the study in its storage
    (created when new): the study and its storage."""
    plan.trials_dir.mkdir(parents=True, exist_ok=True)
    (plan.out / REPRODUCTION).write_text(yaml.safe_dump(reproduction(plan), sort_keys=False))
    return open_study(plan)
