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
from typing import Any, Literal

import jax
import numpy as np

from lvmarl.config import ConfigError, field
from lvmarl.envs.host import is_host
from lvmarl.logging.animation import (
    AnimationError,
    caption_frames,
    check_fps,
    mpe_frames,
    write_animation,
)
from lvmarl.logging.metrics import write_json
from lvmarl.training.batching import map_leading
from lvmarl.training.checkpoint import CheckpointError, Checkpoints, config_digest
from lvmarl.training.host import Film, HostEvaluator, block_key
from lvmarl.training.learner import Learner, eval_outcome_metrics
from lvmarl.training.loop import (
    eval_base_key,
    eval_keys,
    load_run_config,
    make_task,
    mean_returns,
    restore_checkpoint,
    seed_ids,
    seed_keys,
    state_shapes,
)
from lvmarl.training.rollout import evaluate_episodes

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
    evaluate = learner.compile_evaluate(states, keys, block, deterministic, outcomes)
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
        def one(state, key):
            return evaluate_episodes(
                task,
                learner.policy,
                learner.agent_params(state.actor_params),
                key,
                block,
                deterministic,
                apply_step=learner.policy_step if learner.recurrent else None,
                hidden_size=learner.hidden_size,
                record=_mpe_positions,
            )

        return map_leading(one, (states, keys))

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


def run_eval(run_dir: str | Path, options: EvalConfig) -> dict[str, Any]:
    """Evaluate the checkpoint of ``run_dir`` that ``options`` names; writes a JSON file (and an
    animation with ``render``) and returns the result. A bad folder, checkpoint or option
    raises a ``ValueError`` (``CheckpointError``, ``ConfigError``) before anything is written;
    a failed rendering ``EvalError``."""
    run_dir = Path(run_dir)
    config = load_run_config(run_dir, progress=False)
    episodes = options.episodes or config.eval_episodes
    if options.render:
        if options.render_episode >= episodes:
            raise ConfigError(
                f"render_episode={options.render_episode} is not one of the {episodes} "
                "episodes evaluated (0 to episodes-1)"
            )
        if options.fps is not None:
            check_fps(options.format, options.fps)
    if options.render and config.env.startswith("mamujoco/"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # read when the first frame is drawn
    task = make_task(config)
    learner = Learner(config, task)
    seeds = seed_ids(config)
    if options.render_seed is not None and options.render_seed not in seeds:
        raise CheckpointError(
            f"render_seed {options.render_seed} is not a seed of the run; valid choices: "
            f"{', '.join(map(str, seeds))}"
        )
    if options.render and not is_host(task) and _mpe_env(task) is None:
        raise EvalError(f"render=true films MPE and MuJoCo tasks, not {config.env}")
    if options.render and is_host(task) and task.make_render_env is None:
        raise EvalError(f"render=true cannot film {task.name}: it has no renderer")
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
    states = state["learner"]
    block = config.eval_episodes
    index = step if options.key is None else options.key
    film_seed = seeds[0] if options.render_seed is None else options.render_seed
    s_film, j_film = seeds.index(film_seed), options.render_episode
    film: tuple[list[np.ndarray], float, int] | None = None  # frames, episode return, fps
    extras: dict[str, np.ndarray] = {}  # outcome columns per seed (SMAX): win_rate, ...
    if is_host(task):
        shot = None
        if options.render:
            env = _GuardedRender(task.make_render_env())
            shot = Film(s_film, j_film, env, options.render_steps)
        try:
            evaluator = HostEvaluator(
                task, learner, seeds, block, 0, options.deterministic, eval_base_key(config), shot
            )
        except BaseException:
            if shot is not None:
                shot.env.close()
            raise
        try:
            if shot is None:
                returns = evaluator.episode_returns(states.actor_params, index, episodes)
            else:
                returns, filmed = evaluator.film_episode(states.actor_params, index, episodes)
                frames = caption_frames(filmed.frames, filmed.rewards, task.name)
                film = (frames, filmed.episode_return, options.fps or HOST_FPS)
        finally:
            evaluator.close()
    else:
        keys = eval_keys(config, index)
        outcomes = learner.reports_outcomes
        results = _evaluate_jax(
            learner, states, keys, block, episodes, options.deterministic, outcomes
        )
        if outcomes:
            extras = {
                name.removeprefix("eval_"): np.asarray(values)
                for name, values in jax.device_get(eval_outcome_metrics(results)).items()
            }
            results = results.returns
        returns = np.asarray(results)
        if options.render:
            frames, total = _film_mpe(
                task,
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
        entry.update({name: float(values[s]) for name, values in extras.items()})
        if s in stopped:
            entry["stopped"] = stopped[s]["reason"]
        per_seed.append(entry)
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
    if film is not None:
        frames, total, fps = film
        path = out / f"{name}_seed{film_seed}_episode{j_film}.{options.format}"
        try:
            write_animation(frames, path, fps)
        except AnimationError as error:
            raise EvalError(str(error)) from None
        result["animation"] = {
            "file": str(path),
            "seed": film_seed,
            "episode": j_film,  # its return is seeds[...]["returns"][episode]
            "frames": len(frames),
            "fps": fps,
            "episode_return": total,
        }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / f"{name}.json", result)
    return result
