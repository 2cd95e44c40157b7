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

``side_lowerings`` gives the two sides' programs to ``compile_together``, after the program that
makes their inputs (the rollout with ``prepare`` for a JAX task, ``prepare`` alone for a host
task): all of them compile at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal

import jax

from lvmarl.algorithms.batching import map_leading
from lvmarl.runs.program_store import LoweredProgram, Lowering, lower_program
from lvmarl.training.learner import Learner, Shuffles, UpdateInputs
from lvmarl.training.state import LearnerState


def _finished(program: Callable, *args: Any) -> Any:
    return jax.block_until_ready(program(*args))


class OverlappedUpdate:
    """``Learner.update`` of every seed from ``prepare``'s inputs, as two compiled programs run
    at once: ``(states [S, ...], inputs [S, ...], shuffles) -> (states, UpdateMetrics [S, ...])``.

    shuffles: the programs' ``Shuffles``, drawn ahead by ``shuffle(states)`` on the worker
    thread while the calling thread makes the inputs (the epochs' sample orders depend on the
    state's key alone). Then the critics' program runs on the worker thread and the actors' on
    the calling one. The programs (``side_lowerings``), compiled, by name: ``shuffles`` (every
    seed's ``Learner.draw_shuffles``), ``update_actors`` and ``update_critics``. ``close`` stops
    the worker thread."""

    def __init__(self, programs: dict[str, Callable]):
        self._shuffles = programs["shuffles"]
        self._actors = programs["update_actors"]
        self._critics = programs["update_critics"]
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lvmarl-critics")

    def shuffle(self, states: LearnerState) -> Future:
        """Start drawing the ``Shuffles`` of the iteration from ``states`` [S, ...]."""
        return self._worker.submit(_finished, self._shuffles, states)

    def __call__(self, states: LearnerState, inputs: UpdateInputs, shuffles: Future):
        orders: Shuffles = shuffles.result()
        critics = self._worker.submit(_finished, self._critics, states, inputs, orders.critics)
        actors = _finished(self._actors, states, inputs, orders.actors)
        return Learner.assemble(states, inputs, actors, critics.result())

    def close(self) -> None:
        self._worker.shutdown()


def _one_seed(shapes: Any) -> Any:
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), shapes)


def lower_shuffles(learner: Learner, states: Any, inputs: Any) -> LoweredProgram:
    """The program of every seed's ``Learner.draw_shuffles`` (states [S, ...] -> ``Shuffles``
    [S, ...]) for states and ``UpdateInputs`` [S, ...] of these shapes, traced (through the
    learner's program store)."""
    one_seed_inputs = _one_seed(inputs)

    def program(states):
        draw = functools.partial(learner.draw_shuffles, inputs=one_seed_inputs)
        return map_leading(draw, (states,), learner.update_seed_batch)

    return lower_program(learner.programs, "shuffles", program, states)


def lower_side(
    learner: Learner,
    side: Literal["actors", "critics"],
    states: Any,
    inputs: Any,
    orders: Any,
) -> LoweredProgram:
    """The program of one side (``update_actors`` or ``update_critics``) for every seed, traced
    (through the learner's program store) for states, inputs and that side's orders of
    ``Shuffles`` [S, ...] of these shapes."""
    update = learner.update_actors if side == "actors" else learner.update_critics
    batch = learner.update_seed_batch

    def program(states, inputs, orders):
        return map_leading(update, (states, inputs, orders), batch)

    return lower_program(learner.programs, f"update_{side}", program, states, inputs, orders)


def side_lowerings(
    learner: Learner, shapes: Callable[[dict[str, LoweredProgram]], tuple[Any, Any]]
) -> dict[str, Lowering]:
    """The programs of ``OverlappedUpdate`` (``shuffles``, ``update_actors`` and
    ``update_critics``) as lowerings for ``compile_together`` (``runs/program_store.py``).

    shapes: from the programs lowered before them, the shapes of the learner states [S, ...]
    and of the seeds' ``UpdateInputs`` [S, ...] (the outputs of the program that makes them)."""

    def shuffles(lowered: dict[str, LoweredProgram]) -> LoweredProgram:
        return lower_shuffles(learner, *shapes(lowered))

    def lowering(side: Literal["actors", "critics"]) -> Lowering:
        def lower(lowered: dict[str, LoweredProgram]) -> LoweredProgram:
            orders = getattr(lowered["shuffles"].out_info, side)
            return lower_side(learner, side, *shapes(lowered), orders)

        return lower

    return {
        "shuffles": shuffles,
        "update_actors": lowering("actors"),
        "update_critics": lowering("critics"),
    }
