"""``lvmarl eval RUN_DIR``: evaluate a saved policy, and film one of the evaluated episodes.

The policies come from a checkpoint of the run (the latest by default). With the defaults
(deterministic actions, the run's ``eval_episodes``, the key of the checkpoint's iteration)
the returns are those the run itself measured at that iteration: the same compiled program on
the same keys (JAX tasks), the same reset seeds and policy batches (host tasks).

The episodes are played in blocks of the run's ``eval_episodes`` per seed, the layout of the
run's own evaluation: episode j is played in block j // eval_episodes at position
j % eval_episodes, so its return does not depend on ``episodes=`` (the compiled policy's
rounding depends on the shape of its batch, and MuJoCo's dynamics grow a difference of 1e-9
in an action into a different return). Block 0 is the run's evaluation; block b > 0 folds b
into the evaluation's keys. Fewer episodes than a block still play the whole block.

``render=true`` films episode ``render_episode`` of seed ``render_seed`` of that evaluation.
On a host task (MuJoCo) the episode is played in a render environment in its own place in
its block, so the film is the evaluated episode itself. On a JAX task (MPE) its block is
played again by the same computation that also records the positions at every step; the
film's return is that replay's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import jax
import numpy as np

from lvmarl.config.engine import ConfigError, field
from lvmarl.config.train import make_task
from lvmarl.envs.host import is_host
from lvmarl.logging.animation import (
    AnimationError,
    caption_frames,
    check_fps,
    mpe_frames,
    write_animation,
)
from lvmarl.logging.metrics import write_json
from lvmarl.rollout.host_rollout import Film, HostEvaluator, block_key
from lvmarl.rollout.jax_evaluation import JaxEvaluator, eval_outcome_metrics
from lvmarl.runs.checkpoint import CheckpointError, Checkpoints, config_digest
from lvmarl.runs.resume import restore_checkpoint
from lvmarl.runs.run_folder import load_run_config
from lvmarl.training.backends import mean_returns, state_shapes
from lvmarl.training.learner import Learner
from lvmarl.training.seeds import eval_base_key, eval_keys, seed_ids, seed_keys

# Frames per second of a film unless ``fps=`` says otherwise.
HOST_FPS = 20
MPE_FPS = 10


class EvalError(RuntimeError):
    """An evaluation that cannot be done here (not a configuration error); one line."""


@dataclass(frozen=True)
class EvalConfig:
    checkpoint: int | None = field(
        None, "the iteration of the checkpoint to evaluate (default: the latest)", min=0
    )
    episodes: int | None = field(
        None, "episodes per seed (default: the run's eval_episodes)", min=1
    )
    deterministic: bool = field(True, "the policies' modes (true) or sampled actions (false)")
    key: int | None = field(
        None,
        "evaluation key index (default: the checkpoint's iteration: the key the run's own "
        "evaluation there used)",
        min=0,
    )
    render: bool = field(
        False, "also write an animation of one evaluated episode (MPE and MuJoCo tasks)"
    )
    render_seed: int | None = field(None, "the training seed to film (default: the first)", min=0)
    render_episode: int = field(0, "the episode of the evaluation to film (0: the first)", min=0)
    render_steps: int | None = field(
        None, "at most this many steps filmed, one frame each (default: all)", min=1
    )
    format: Literal["gif", "mp4"] = field("gif", "animation format (mp4 needs ffmpeg)")
    fps: int | None = field(
        None,
        f"animation frames per second (default: {HOST_FPS} for MuJoCo, {MPE_FPS} for MPE; a "
        "GIF plays at most 50)",
        min=1,
    )
    out: str = field("", "folder for the results (default RUN_DIR/eval)")


def _mpe_env(task: Any) -> Any | None:
    """The jaxmarl MPE environment under a JAX task, or None."""
    env = getattr(task, "env", None)
    if env is None or not all(hasattr(env, a) for a in ("rad", "colour", "num_agents")):
        return None
    return env


def _block_keys(keys: jax.Array, block: int) -> jax.Array:
    """The keys [S, 2] of block ``block`` of a JAX task's evaluation whose keys are ``keys``."""
    return keys if block == 0 else jax.vmap(lambda key: block_key(key, block))(keys)


def _evaluate_jax(learner, states, keys, block, episodes, deterministic, outcomes):
    """Returns [S, episodes] (an ``Evaluation`` with ``outcomes``) of a JAX task, in blocks of
    ``block`` episodes, each played by the run's own evaluation program."""
    evaluate = JaxEvaluator(learner).compile_evaluate(states, keys, block, deterministic, outcomes)
    blocks = [
        jax.device_get(evaluate(states, _block_keys(keys, b))) for b in range(-(-episodes // block))
    ]
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=1)[:, :episodes], *blocks)


def _mpe_positions(env_state: Any) -> jax.Array:
    """Every entity's position [entities, 2] (batched: [K, entities, 2]) of an MPE state."""
    return env_state.env_state.p_pos


def _film_mpe(task, learner, states, keys, block, deterministic, s, position, steps):
    """Episode ``position`` of seed index ``s`` in the block of ``block`` episodes drawn from
    ``keys`` [S, 2], replayed by the evaluation's computation with its positions recorded:
    its frames (one per step, at most ``steps``) and its team return."""

    def recorded(states, keys):
        evaluator = JaxEvaluator(learner)
        return evaluator.evaluate_seeds(states, keys, block, deterministic, record=_mpe_positions)

    evaluation, recording = jax.device_get(jax.jit(recorded)(states, keys))
    length = int(np.asarray(recording.running)[s, :, position].sum())
    count = min(length, steps or length)
    positions = np.asarray(recording.states)[s, :count, position]
    rewards = np.asarray(recording.reward)[s, :count, position]
    env = _mpe_env(task)
    colours = np.stack([np.asarray(c, np.float64).reshape(-1)[:3] for c in env.colour])
    frames = mpe_frames(positions, np.asarray(env.rad), colours, env.num_agents, rewards, task.name)
    return frames, float(np.asarray(evaluation.returns)[s, position])


class _GuardedRender:
    """A render environment whose rendering failures become one-line ``EvalError``s naming
    the OpenGL backend."""

    def __init__(self, env: Any):
        self.env = env

    def reset(self, seed: int | None = None) -> Any:
        return self.env.reset(seed=seed)

    def step(self, actions: np.ndarray) -> Any:
        return self.env.step(actions)

    def render(self) -> np.ndarray:
        try:
            return self.env.render()
        except Exception as error:
            raise EvalError(_gl_hint(error)) from None

    def close(self) -> None:
        self.env.close()


def _gl_hint(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    first = f"{type(error).__name__}: {text[0]}" if text else type(error).__name__
    backend = os.environ.get("MUJOCO_GL", "")
    return (
        f"rendering failed ({first}); MuJoCo needs an OpenGL backend: set MUJOCO_GL=egl or "
        f"MUJOCO_GL=osmesa (now {backend or 'unset'})"
    )


class _Evaluated(NamedTuple):
    """An evaluation's returns [S, K], outcome columns per seed (SMAX: win_rate, ...), and the
    film (frames, episode return, frames per second) when one was asked for."""

    returns: np.ndarray
    extras: dict[str, np.ndarray]
    film: tuple[list[np.ndarray], float, int] | None


def run_eval(run_dir: str | Path, options: EvalConfig) -> dict[str, Any]:
    """Evaluate the checkpoint of ``run_dir`` that ``options`` names; writes a JSON file (and an
    animation with ``render``) and returns the result. A bad folder, checkpoint or option
    raises a ``ValueError`` (``CheckpointError``, ``ConfigError``) before anything is written;
    a failed rendering ``EvalError``."""
    run_dir = Path(run_dir)
    config = load_run_config(run_dir, progress=False)
    episodes = options.episodes or config.eval_episodes
    _check_render_options(options, episodes)
    if options.render and config.env.startswith("mamujoco/"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # read when the first frame is drawn
    task = make_task(config)
    learner = Learner(config, task)
    seeds = seed_ids(config)
    _check_film(options, config, task, seeds)
    step, state, meta = _restore(run_dir, options, learner, task)
    index = step if options.key is None else options.key
    film_seed = seeds[0] if options.render_seed is None else options.render_seed
    evaluate = _evaluate_host if is_host(task) else _evaluate_jax_task
    evaluated = evaluate(
        learner, state["learner"], index, episodes, options, seeds.index(film_seed)
    )
    per_seed = _seed_entries(seeds, evaluated, meta)
    good = [e["mean_return"] for e in per_seed if e["status"] == "ok"]
    wins = [e["win_rate"] for e in per_seed if e["status"] == "ok" and "win_rate" in e]
    mode = "deterministic" if options.deterministic else "stochastic"
    out = Path(options.out) if options.out else run_dir / "eval"
    name = f"checkpoint_{step}_{mode}_{episodes}ep_key{index}"
    result: dict[str, Any] = {
        "run": str(run_dir),
        "env": config.env,
        "algo": config.algo,
        "checkpoint": step,
        "iteration": meta["iteration"],
        "episodes": episodes,
        "deterministic": options.deterministic,
        "key": index,
        "seeds": per_seed,
        "mean_return": float(np.mean(good)) if good else None,
        "win_rate": float(np.mean(wins)) if wins else None,  # tasks that report outcomes
        "file": str(out / f"{name}.json"),
    }
    if evaluated.film is not None:
        path = out / f"{name}_seed{film_seed}_episode{options.render_episode}.{options.format}"
        result["animation"] = _write_film(evaluated.film, path, film_seed, options.render_episode)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / f"{name}.json", result)
    return result


def _check_render_options(options: EvalConfig, episodes: int) -> None:
    """Refuse a film of an episode that is not evaluated, or a frame rate the format lacks."""
    if not options.render:
        return
    if options.render_episode >= episodes:
        raise ConfigError(
            f"render_episode={options.render_episode} is not one of the {episodes} "
            "episodes evaluated (0 to episodes-1)"
        )
    if options.fps is not None:
        check_fps(options.format, options.fps)


def _check_film(options: EvalConfig, config: Any, task: Any, seeds: list[int]) -> None:
    """Refuse a film of a seed the run did not train, or of a task that cannot be filmed."""
    if options.render_seed is not None and options.render_seed not in seeds:
        raise CheckpointError(
            f"render_seed {options.render_seed} is not a seed of the run; valid choices: "
            f"{', '.join(map(str, seeds))}"
        )
    if options.render and not is_host(task) and _mpe_env(task) is None:
        raise EvalError(f"render=true films MPE and MuJoCo tasks, not {config.env}")
    if options.render and is_host(task) and task.make_render_env is None:
        raise EvalError(f"render=true cannot film {task.name}: it has no renderer")


def _restore(
    run_dir: Path, options: EvalConfig, learner: Learner, task: Any
) -> tuple[int, Any, dict[str, Any]]:
    """The checkpoint ``options`` names (the latest by default): its iteration, state and
    meta."""
    config = learner.config
    checkpoints = Checkpoints(run_dir, writable=False)
    try:
        steps = checkpoints.steps()
        if not steps:
            raise CheckpointError(f"run folder {str(run_dir)!r} has no checkpoint to evaluate")
        step = steps[-1] if options.checkpoint is None else options.checkpoint
        if step not in steps:
            raise CheckpointError(
                f"no checkpoint {step} in {str(checkpoints.directory)!r}; valid choices: "
                f"{', '.join(map(str, steps))}"
            )
        target = state_shapes(learner, task, seed_keys(config))
        state, meta = restore_checkpoint(checkpoints, step, target, config_digest(config))
    finally:
        checkpoints.close()
    return step, state, meta


def _evaluate_host(
    learner: Learner, states: Any, index: int, episodes: int, options: EvalConfig, s_film: int
) -> _Evaluated:
    """A host task's evaluation ``index``, filming episode ``render_episode`` of seed index
    ``s_film`` with ``render``."""
    task, config = learner.task, learner.config
    shot = None
    if options.render:
        env = _GuardedRender(task.make_render_env())
        shot = Film(s_film, options.render_episode, env, options.render_steps)
    try:
        evaluator = HostEvaluator(
            task,
            learner,
            seed_ids(config),
            config.eval_episodes,
            0,
            options.deterministic,
            eval_base_key(config),
            shot,
        )
    except BaseException:
        if shot is not None:
            shot.env.close()
        raise
    try:
        if shot is None:
            returns = evaluator.episode_returns(states.actor_params, index, episodes)
            return _Evaluated(returns, {}, None)
        returns, filmed = evaluator.film_episode(states.actor_params, index, episodes)
        frames = caption_frames(filmed.frames, filmed.rewards, task.name)
        return _Evaluated(returns, {}, (frames, filmed.episode_return, options.fps or HOST_FPS))
    finally:
        evaluator.close()


def _evaluate_jax_task(
    learner: Learner, states: Any, index: int, episodes: int, options: EvalConfig, s_film: int
) -> _Evaluated:
    """A JAX task's evaluation ``index`` (its outcomes too), filming episode ``render_episode``
    of seed index ``s_film`` with ``render`` (MPE)."""
    config, block = learner.config, learner.config.eval_episodes
    keys = eval_keys(config, index)
    outcomes = learner.reports_outcomes
    results = _evaluate_jax(learner, states, keys, block, episodes, options.deterministic, outcomes)
    extras: dict[str, np.ndarray] = {}
    if outcomes:
        extras = {
            name.removeprefix("eval_"): np.asarray(values)
            for name, values in jax.device_get(eval_outcome_metrics(results)).items()
        }
        results = results.returns
    film = None
    if options.render:
        j_film = options.render_episode
        frames, total = _film_mpe(
            learner.task,
            learner,
            states,
            _block_keys(keys, j_film // block),
            block,
            options.deterministic,
            s_film,
            j_film % block,
            options.render_steps,
        )
        film = (frames, total, options.fps or MPE_FPS)
    return _Evaluated(np.asarray(results), extras, film)


def _seed_entries(
    seeds: list[int], evaluated: _Evaluated, meta: dict[str, Any]
) -> list[dict[str, Any]]:
    """The result's entry of every seed: its returns, their statistics, its outcome columns,
    and whether the run had stopped it."""
    returns = evaluated.returns
    means = mean_returns(returns)
    stopped = {entry["index"]: entry for entry in meta.get("stopped", [])}
    per_seed = []
    for s, seed in enumerate(seeds):
        entry = {
            "seed": seed,
            "status": "stopped" if s in stopped else "ok",
            "mean_return": float(means[s]),
            "std_return": float(np.std(returns[s])),
            "min_return": float(np.min(returns[s])),
            "max_return": float(np.max(returns[s])),
            "returns": [float(r) for r in returns[s]],
        }
        entry.update({name: float(values[s]) for name, values in evaluated.extras.items()})
        if s in stopped:
            entry["stopped"] = stopped[s]["reason"]
        per_seed.append(entry)
    return per_seed


def _write_film(
    film: tuple[list[np.ndarray], float, int], path: Path, seed: int, episode: int
) -> dict[str, Any]:
    """Write the film's animation to ``path``; returns the result's ``animation`` entry."""
    frames, total, fps = film
    try:
        write_animation(frames, path, fps)
    except AnimationError as error:
        raise EvalError(str(error)) from None
    return {
        "file": str(path),
        "seed": seed,
        "episode": episode,  # its return is seeds[...]["returns"][episode]
        "frames": len(frames),
        "fps": fps,
        "episode_return": total,
    }
