"""A JAX task's training as one compiled program: the rollout (``rollout/acting.py``) then the
update (``training/learner.py``), ``iterations`` times, for every seed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.extend.core import jaxpr_as_fun

from lvmarl.algorithms.batching import map_leading
from lvmarl.rollout.acting import Acting
from lvmarl.rollout.jax_rollout import RolloutState
from lvmarl.runs.program_store import LoweredProgram, compile_program, lower_program
from lvmarl.training.learner import Learner
from lvmarl.training.state import LearnerState


class TrainingProgram:
    """``iteration`` is a pure function of one seed's states; ``run_chunk`` maps it over the
    seeds and loops it; ``compile_chunk`` and ``compile_chunks`` compile that loop ahead of
    time, in the learner's program store."""

    def __init__(self, learner: Learner, acting: Acting | None = None):
        self.learner = learner
        self.acting = Acting(learner) if acting is None else acting

    def iteration(self, state: LearnerState, rollout_state: RolloutState):
        """One training iteration of one seed on a JAX task: (state, rollout_state, metrics)."""
        rollout_state, trajectory = self.acting.rollout(state, rollout_state)
        state, metrics = self.learner.update(state, trajectory)
        return state, rollout_state, metrics

    def rollout_and_prepare(self, state: LearnerState, rollout_state: RolloutState):
        """One iteration's rollout of one seed and the update's inputs made of it
        (``Learner.prepare``): (rollout_state, ``UpdateInputs``). The rest of the iteration is
        ``Learner.update_actors`` and ``update_critics`` (``training/overlap.py``)."""
        rollout_state, trajectory = self.acting.rollout(state, rollout_state)
        return rollout_state, self.learner.prepare(state, trajectory)

    def rollout_and_prepare_seeds(self, states: LearnerState, rollout_states: RolloutState):
        """``rollout_and_prepare`` of every seed [S, ...], ``update_seed_batch`` at a time."""
        return map_leading(
            self.rollout_and_prepare, (states, rollout_states), self.learner.update_seed_batch
        )

    def run_chunk(
        self,
        states: LearnerState,
        rollout_states: RolloutState,
        iterations: int,
        count: jax.Array | None = None,
    ):
        """``iterations`` iterations of every seed [S, ...] of a JAX task; metrics
        [S, iterations, ...].

        count: a traced int32 ≤ ``iterations``: only the first ``count`` iterations run (a
        loop with a dynamic trip count), and the metrics past them are zeros. One compiled
        program then serves every chunk of up to ``iterations`` iterations, the shorter last
        chunk of a run included, with the same numbers as the program of that length.

        Each iteration maps ``iteration`` (rollout, then update) over the seeds,
        ``update_seed_batch`` at a time: on a CPU one seed after another, so that only one
        seed's trajectory is held at a time and a seed computes what it computes alone
        (the same numbers in the default build; docs/performance.md, "Choices made for the
        CPU").
        """
        seed_batch = self.learner.update_seed_batch

        def one_iteration(carry):
            states, rollout_states, metrics = map_leading(self.iteration, carry, seed_batch)
            return (states, rollout_states), metrics

        carry = (states, rollout_states)
        if count is None:
            carry, metrics = jax.lax.scan(
                lambda carry, _: one_iteration(carry), carry, None, length=iterations
            )
        else:
            # one trace of the iteration gives the metrics' shapes and the loop's body
            traced, shapes = jax.make_jaxpr(one_iteration, return_shape=True)(carry)
            outputs = jax.tree.structure(shapes)
            buffer = jax.tree.map(lambda s: jnp.zeros((iterations,) + s.shape, s.dtype), shapes[1])

            def body(index, loop):
                carry, buffer = loop
                leaves = jaxpr_as_fun(traced)(*jax.tree.leaves(carry))
                carry, metrics = jax.tree.unflatten(outputs, leaves)
                buffer = jax.tree.map(lambda b, m: b.at[index].set(m), buffer, metrics)
                return carry, buffer

            carry, metrics = jax.lax.fori_loop(0, count, body, (carry, buffer))
        states, rollout_states = carry
        return states, rollout_states, jax.tree.map(lambda m: jnp.swapaxes(m, 0, 1), metrics)

    def compile_chunk(self, states: LearnerState, rollout_states: RolloutState, iterations: int):
        """Compile ``run_chunk`` ahead of time (so compile time is measured apart). The input
        states stay valid (no buffer donation): the loop keeps them as every seed's last good
        state until the chunk's numbers are checked."""

        def chunk(states, rollout_states):
            return self.run_chunk(states, rollout_states, iterations)

        name = f"chunk{iterations}"
        return compile_program(self.learner.programs, name, chunk, states, rollout_states)

    def compile_chunks(self, states: LearnerState, rollout_states: RolloutState, iterations: int):
        """Compile one program for chunks of 1 to ``iterations`` iterations: (states,
        rollout_states, count) -> ``run_chunk`` with that ``count`` (an int32 array), metrics
        [S, iterations, ...] of which the first ``count`` iterations are real. A run whose
        last chunk is shorter compiles once instead of twice."""
        return self.lower_chunks(states, rollout_states, iterations).compile()

    def lower_chunks(
        self, states: LearnerState, rollout_states: RolloutState, iterations: int
    ) -> LoweredProgram:
        """``compile_chunks``' program, traced through the program store and not yet
        compiled."""

        def chunk(states, rollout_states, count):
            return self.run_chunk(states, rollout_states, iterations, count)

        count = jnp.asarray(iterations, jnp.int32)
        name = f"chunks{iterations}"
        return lower_program(self.learner.programs, name, chunk, states, rollout_states, count)

    def lower_rollout_and_prepare(
        self, states: LearnerState, rollout_states: RolloutState
    ) -> LoweredProgram:
        """``rollout_and_prepare_seeds``' program, traced through the program store and not
        yet compiled: its outputs' shapes (``out_info[1]``, the seeds' ``UpdateInputs``) are
        the two sides' inputs (``training/overlap.py``)."""
        programs = self.learner.programs
        rollout_and_prepare = self.rollout_and_prepare_seeds
        return lower_program(
            programs, "rollout_and_prepare", rollout_and_prepare, states, rollout_states
        )
