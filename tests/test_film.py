"""Films of evaluated episodes on MaMuJoCo (``lvmarl eval render=true``).

- Episode j of an evaluation is played at the same place of the same batch layout whatever
  the number of episodes asked for, so its return does not change with ``episodes=``.
- The film is of the evaluated episode itself: the same start, the same return, and playing it
  in a render environment changes no evaluated number.
- Every step is one frame (a GIF keeps them all, at the asked frame rate).
- The camera follows the robot on every task family (checked by hiding the robot's geometry:
  a frame that does not change has no robot in it).

Frames are drawn with EGL (Mesa's software renderer where there is no GPU; ``.ci/run``
installs it when it is missing).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from lvmarl import cli
from lvmarl.config.engine import build
from lvmarl.config.train import TrainConfig, make_config_and_task
from lvmarl.logging.animation import (
    AnimationError,
    caption_frames,
    check_fps,
    gif_durations,
    write_animation,
)
from lvmarl.rollout.host_rollout import Film, HostEvaluator, eval_seed
from lvmarl.training.learner import Learner
from lvmarl.training.loop import train
from lvmarl.training.seeds import seed_ids, seed_keys

os.environ.setdefault("MUJOCO_GL", "egl")  # read when a viewer is made, at the first frame

# the tests share module fixtures: one worker builds them once
pytestmark = pytest.mark.xdist_group("film")

EPISODE = 30  # steps per episode: HalfCheetah never ends earlier
TINY = dict(
    env="mamujoco/HalfCheetah-2x3",
    episode_length=EPISODE,
    seeds=2,
    hidden=(8, 8),
    eval_episodes=2,
)


@pytest.fixture(scope="module")
def policy():
    """Two seeds' policies on HalfCheetah-2x3, perturbed so that they move the robot."""
    config, task = make_config_and_task(TINY)
    learner = Learner(config, task)
    params = learner.init_seeds(seed_keys(config)).actor_params
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    noisy = [x + 0.5 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return task, learner, seed_ids(config), jax.tree.unflatten(tree, noisy)


def test_episode_j_has_the_same_return_whatever_the_number_of_episodes(policy):
    task, learner, seeds, params = policy
    for deterministic in (True, False):
        evaluator = HostEvaluator(task, learner, seeds, 2, 0, deterministic, jax.random.PRNGKey(3))
        try:
            one = evaluator.episode_returns(params, 5, episodes=1)
            block = evaluator.episode_returns(params, 5)
            five = evaluator.episode_returns(params, 5, episodes=5)
            mean = evaluator(params, 5)
        finally:
            evaluator.close()
        assert one.shape == (2, 1) and block.shape == (2, 2) and five.shape == (2, 5)
        np.testing.assert_array_equal(five[:, :1], one)
        np.testing.assert_array_equal(five[:, :2], block)
        # the run's own evaluation: the mean of its one block
        np.testing.assert_array_equal(mean, block.mean(axis=1).astype(np.float32))
        # five different episodes per seed (three blocks, each with its own starts and keys)
        assert all(len(set(row)) == 5 for row in five.tolist())


@pytest.mark.parametrize("seed_index, episode, steps", [(0, 0, None), (1, 3, 7)])
def test_the_film_is_the_evaluated_episode(policy, seed_index, episode, steps):
    task, learner, seeds, params = policy
    plain = HostEvaluator(task, learner, seeds, 2, 0)
    try:
        expected = plain.episode_returns(params, 5, episodes=4)
    finally:
        plain.close()
    film = Film(seed_index, episode, task.make_render_env(), steps)
    evaluator = HostEvaluator(task, learner, seeds, 2, 0, film=film)
    try:
        returns, filmed = evaluator.film_episode(params, 5, episodes=4)
    finally:
        evaluator.close()
    # the render environment in the episode's place changes no number
    np.testing.assert_array_equal(returns, expected)
    assert filmed.episode_return == returns[seed_index, episode]
    assert len(filmed.frames) == (steps or EPISODE) and filmed.rewards.shape == (EPISODE,)
    # its start is that episode's: a fresh environment reset with the episode's seed
    fresh = task.make_render_env()
    try:
        fresh.reset(seed=eval_seed(seeds[seed_index], 5, episode))
        first = fresh.render()
        fresh.reset(seed=eval_seed(seeds[seed_index], 5, episode + 1))
        other = fresh.render()
    finally:
        fresh.close()
    np.testing.assert_array_equal(filmed.frames[0], first)
    assert not np.array_equal(filmed.frames[0], other)
    # the robot moves, and so does the picture, at every step
    frames = filmed.frames
    assert all(not np.array_equal(frames[t], frames[t + 1]) for t in range(len(frames) - 1))


def _pixels_of(model, render, geoms: np.ndarray) -> float:
    """The fraction of a frame's pixels that change when the ``geoms`` (a mask) are hidden in
    ``model``, the model ``render`` draws from."""
    shown = render()
    rgba, material = model.geom_rgba.copy(), model.geom_matid.copy()
    model.geom_rgba[geoms, 3] = 0.0  # MuJoCo draws no geom of alpha 0
    model.geom_matid[geoms] = -1
    try:
        hidden = render()
    finally:
        model.geom_rgba[:], model.geom_matid[:] = rgba, material
    return float(np.any(shown != hidden, axis=-1).mean())


def _robot_pixels(model, render) -> float:
    return _pixels_of(model, render, model.geom_bodyid != 0)


def _quiet_mujoco() -> None:
    """MuJoCo's compiler warnings as Python warnings, as the tasks route them (instead of a
    MUJOCO_LOG.TXT file in the working folder)."""
    from lvmarl.envs.mamujoco import _route_mujoco_warnings

    _route_mujoco_warnings()


def _move_robot(model, data, metres: float) -> None:
    """Carry the robot ``metres`` along x (its root joint's first coordinate)."""
    import mujoco

    data.qpos[0] += metres
    mujoco.mj_forward(model, data)


@pytest.mark.parametrize(
    "name",
    [
        "HalfCheetah-6x1",
        "Ant-8x1",
        "Humanoid-17x1",
        "Walker2d-6x1",
        "ManySegmentSwimmer-10x2",
        "ManySegmentAnt-2x1",
    ],
)
def test_the_camera_follows_the_robot_on_every_task_family(name):
    """A render environment's frames (``MujocoFrames`` on its simulation): the robot at its
    start and 30 m further, and a floor under it 600 m further."""
    from lvmarl.envs.mamujoco import FRAME_SIZE, make_mamujoco
    from lvmarl.envs.mujoco_frames import MujocoFrames

    env = make_mamujoco(name).make_env()
    base = env.single_agent_env.unwrapped
    frames = MujocoFrames(base.model, base.data, *FRAME_SIZE)
    drawn = frames.model  # the copy the frames are drawn from
    try:
        env.reset(seed=0)
        assert frames.render().shape == (FRAME_SIZE[1], FRAME_SIZE[0], 3)
        assert _robot_pixels(drawn, frames.render) > 0.01
        _move_robot(base.model, base.data, 30.0)
        assert _robot_pixels(drawn, frames.render) > 0.01
        _move_robot(base.model, base.data, 570.0)
        assert _robot_pixels(drawn, frames.render) > 0.01
        floor = (drawn.geom_bodyid == 0) & (drawn.geom_type == 0)  # mjGEOM_PLANE
        assert _pixels_of(drawn, frames.render, floor) > 0.2
    finally:
        frames.close()
        env.close()


def test_gymnasiums_default_camera_loses_the_robot():
    """The check above can fail: Gymnasium's own default view stays where the robot started."""
    import gymnasium

    _quiet_mujoco()
    env = gymnasium.make("HalfCheetah-v5", render_mode="rgb_array", width=320, height=240)
    try:
        env.reset(seed=0)
        base = env.unwrapped
        assert _robot_pixels(base.model, env.render) > 0.01
        _move_robot(base.model, base.data, 30.0)
        assert _robot_pixels(base.model, env.render) == 0.0
    finally:
        env.close()


def test_a_model_without_a_track_camera_is_followed_by_its_root_body():
    import gymnasium
    import mujoco

    from lvmarl.envs.mujoco_frames import MujocoFrames

    assets = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets"
    xml = (assets / "half_cheetah.xml").read_text()
    _quiet_mujoco()
    model = mujoco.MjModel.from_xml_string(re.sub(r"<camera [^>]*/>", "", xml))
    assert model.ncam == 0
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    frames = MujocoFrames(model, data, 320, 240)
    try:
        assert _robot_pixels(frames.model, frames.render) > 0.01
        _move_robot(model, data, 30.0)
        assert _robot_pixels(frames.model, frames.render) > 0.01
    finally:
        frames.close()


def test_a_gif_keeps_every_frame_at_the_frame_rate(tmp_path):
    still = [np.full((40, 60, 3), 200, np.uint8)] * 12  # a robot that does not move
    path = write_animation(caption_frames(still, np.zeros(12), "still"), tmp_path / "a.gif", 30)
    with Image.open(path) as image:
        assert image.n_frames == 12
        durations = []
        for i in range(12):
            image.seek(i)
            durations.append(image.info["duration"])
    assert durations == gif_durations(12, 30) == [30, 40, 30, 30, 40, 30] * 2
    assert sum(gif_durations(30, 30)) == 1000 and gif_durations(3, 20) == [50, 50, 50]
    # identical frames would be merged by the encoder: refused, and no file is left
    with pytest.raises(AnimationError, match="merged 11 identical"):
        write_animation(still, tmp_path / "b.gif", 30)
    assert not (tmp_path / "b.gif").exists()
    with pytest.raises(ValueError, match="at most 50 frames per second"):
        check_fps("gif", 60)
    check_fps("mp4", 60)


# -- lvmarl eval on a trained run ----------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("film") / "run"
    run = dict(
        TINY,
        algo="clip_happo",
        n_envs=2,
        rollout_len=15,
        total_steps=60,
        ppo_epochs=1,
        critic_epochs=1,
        log_interval=2,
        eval_interval=2,
        checkpoint_interval=2,
        progress=False,
        out=str(out),
    )
    return out, train(build(TrainConfig, run))


def test_eval_reproduces_the_run_and_films_the_episode_it_names(trained, tmp_path, capsys):
    run_dir, summary = trained
    assert cli.main(["eval", str(run_dir), f"out={tmp_path / 'a'}", "render=true"]) == 0
    (written,) = (tmp_path / "a").glob("*.json")
    result = json.loads(written.read_text())
    assert [s["mean_return"] for s in result["seeds"]] == summary["final_eval_return"]
    animation = result["animation"]
    assert animation["seed"] == 0 and animation["episode"] == 0 and animation["fps"] == 20
    assert animation["episode_return"] == result["seeds"][0]["returns"][0]
    assert animation["frames"] == EPISODE
    with Image.open(animation["file"]) as image:
        assert image.n_frames == EPISODE and image.info["duration"] == 50
    assert "episode 0, 30 frames at 20 fps" in capsys.readouterr().out
    # fewer or more episodes: the same first episodes; a film of another seed's third one
    first = {}
    for episodes, extra in ((1, []), (3, ["render=true", "render_seed=1", "render_episode=2"])):
        out = tmp_path / f"e{episodes}"
        assert cli.main(["eval", str(run_dir), f"out={out}", f"episodes={episodes}", *extra]) == 0
        (written,) = out.glob("*.json")
        first[episodes] = json.loads(written.read_text())
    for s in range(2):
        returns = result["seeds"][s]["returns"]
        assert first[1]["seeds"][s]["returns"] == returns[:1]
        assert first[3]["seeds"][s]["returns"][:2] == returns
    animation = first[3]["animation"]
    assert animation["seed"] == 1 and animation["episode"] == 2
    assert animation["episode_return"] == first[3]["seeds"][1]["returns"][2]


def test_a_film_of_an_episode_not_evaluated_is_a_config_error(trained, tmp_path, capsys):
    run_dir, _ = trained
    out = tmp_path / "none"
    args = ["eval", str(run_dir), f"out={out}", "render=true", "episodes=2", "render_episode=2"]
    assert cli.main(args) == 2
    assert "render_episode=2 is not one of the 2 episodes" in capsys.readouterr().err
    assert cli.main(["eval", str(run_dir), f"out={out}", "render=true", "fps=60"]) == 2
    assert not out.exists()
