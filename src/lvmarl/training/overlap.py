"""The actors and the critics trained at the same time, on two threads.

Once ``Learner.prepare`` has made its inputs of a trajectory (values, advantages, each side's
samples, keys and learning rates), the actors and the critics train on data of their own from
parameters of their own: neither reads what the other writes. In one compiled program XLA's CPU
backend runs their loops one after the other, and small matrix products do not keep a second
core busy. ``OverlappedUpdate`` compiles them as two programs and calls the critics' from a
worker thread while the actors' runs on the calling one (XLA runs a program without holding
Python's lock), so an iteration costs the slower side's time instead of both sides'. Larger
products keep both cores busy already, and two such programs at once contend for them: there
``overlap`` defaults to false (``config.train.OVERLAP_MAX_PRODUCT``). Each program computes
what the same part computes inside ``Learner.update``: with MLP networks the numbers are the
same bit for bit (tests/test_overlap.py). A recurrent network's GRU is compiled into different
fused kernels when its parts are programs of their own, which round differently in float32's
last bits, so ``overlap`` is not its default.

``compile_overlapped`` compiles the program that makes the inputs (the rollout with
``prepare`` for a JAX task, ``prepare`` alone for a host task) and the two sides' programs at
once, beside other work (the states' initialization and the evaluation's compile).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, NamedTuple

import jax

from lvmarl.algorithms.batching import map_leading
from lvmarl.runs.program_store import LoweredProgram, lower_program
from lvmarl.training.learner import Learner, UpdateInputs
from lvmarl.training.state import LearnerState


def _finished(program: Callable, *args: Any) -> Any:
    return jax.block_until_ready(program(*args))


class OverlappedUpdate:
    """``Learner.update`` of every seed from ``prepare``'s inputs, as two compiled programs run
    at once: ``(states [S, ...], inputs [S, ...]) -> (states, UpdateMetrics [S, ...])``.

    actors, critics: the compiled ``update_actors`` and ``update_critics`` of every seed
    (``lower_side``). The critics' program is called from a worker thread of its own, which
    ``close`` stops."""

    def __init__(self, actors: Callable, critics: Callable):
        self._actors = actors
        self._critics = critics
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lvmarl-critics")

    def __call__(self, states: LearnerState, inputs: UpdateInputs):
        critics = self._worker.submit(_finished, self._critics, states, inputs)
        actors = _finished(self._actors, states, inputs)
        return Learner.assemble(states, inputs, actors, critics.result())

    def close(self) -> None:
        self._worker.shutdown()


def lower_side(
    learner: Learner, side: Literal["actors", "critics"], states: Any, inputs: Any
) -> LoweredProgram:
    """The program of one side (``update_actors`` or ``update_critics``) for every seed, traced
    (through the learner's program store) for states [S, ...] and inputs [S, ...] of these
    shapes."""
    update = learner.update_actors if side == "actors" else learner.update_critics
    batch = learner.update_seed_batch

    def program(states, inputs):
        return map_leading(update, (states, inputs), batch)

    return lower_program(learner.programs, f"update_{side}", program, states, inputs)


class Overlapped(NamedTuple):
    """What ``compile_overlapped`` compiled: the program that makes the inputs, the update,
    and what ``during`` returned."""

    front: Callable
    update: OverlappedUpdate
    during: Any


def compile_overlapped(
    learner: Learner,
    lower_front: Callable[[], LoweredProgram],
    inputs: Callable[[Any], Any],
    states: Any,
    during: Callable[[], Any] = lambda: None,
) -> Overlapped:
    """Trace the program that makes the inputs (``lower_front()``, its outputs holding the
    seeds' ``UpdateInputs``) on this thread while ``during()`` runs on a worker thread, then
    compile it and the two sides' programs on worker threads too.

    inputs: picks the ``UpdateInputs`` shapes out of the traced program's ``out_info``;
    states: the learner states' shapes [S, ...]. Tracing holds Python's lock and XLA's compiles
    do not, so the traces run while the other threads compile."""
    with ThreadPoolExecutor(max_workers=3, thread_name_prefix="lvmarl-compile") as pool:
        done = pool.submit(during)
        front = lower_front()
        inputs_shapes = inputs(front.out_info)

        def side(name: Literal["actors", "critics"]) -> Callable:
            return lower_side(learner, name, states, inputs_shapes).compile()

        compiled_front = pool.submit(front.compile)
        actors = pool.submit(side, "actors")
        critics = side("critics")
        update = OverlappedUpdate(actors.result(), critics)
        return Overlapped(compiled_front.result(), update, done.result())
