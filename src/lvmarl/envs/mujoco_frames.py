"""Frames of a MuJoCo simulation for films (``lvmarl eval render=true``), seen through a camera
that follows the robot.

Gymnasium's MuJoCo models, and Gymnasium-Robotics' generated many-segment ones, define a camera
named ``track`` that follows the centre of mass of the robot's root body (MuJoCo's
``trackcom`` mode); a film is seen through it. A model without one gets a free camera that
tracks its root body. Gymnasium's own ``render()`` does neither by default: without a camera
name it uses a free camera that stays where the robot started.

The frames are drawn from a copy of the model whose floor (the world's planes) is drawn 100
times wider, with checkers of the same size: Gymnasium's floors are drawn 40 m wide, and a
running robot leaves them within a few hundred steps. The simulation's own model is not
changed (a plane's contacts do not depend on its drawn size anyway).

The OpenGL backend is the one ``MUJOCO_GL`` names when the first frame is drawn (Gymnasium's
offscreen viewer reads it then): ``egl`` or ``osmesa`` on a machine without a display.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

TRACK_CAMERA = "track"
# The camera of a model without a "track" camera: a side view from 20 degrees above, three
# times the robot's radius away (the whole robot in a 320x240 frame, as large as it fits).
_SIDE_AZIMUTH = 90.0
_SIDE_ELEVATION = -20.0
_DISTANCE_PER_RADIUS = 3.0
FLOOR_SCALE = 100.0


def robot_radius(model: Any, data: Any) -> float:
    """The radius [m] of the sphere around body 1's centre of mass that holds every geom of
    every body but the world's (after ``mj_forward``)."""
    robot = model.geom_bodyid != 0
    offsets = data.geom_xpos[robot] - data.subtree_com[1]
    return float(np.max(np.linalg.norm(offsets, axis=1) + model.geom_rbound[robot]))


def aim_film_camera(camera: Any, model: Any, data: Any) -> Any:
    """Point ``camera`` (a ``mujoco.MjvCamera``) at the robot of ``model`` (simulated in
    ``data``): the model's ``track`` camera, or else a camera that tracks the centre of mass
    of body 1 (the first body under the world, the robot's root). Returns ``camera``."""
    import mujoco

    track = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, TRACK_CAMERA)
    if track >= 0:
        camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        camera.fixedcamid = track
        return camera
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.fixedcamid = -1
    camera.trackbodyid = 1
    camera.distance = _DISTANCE_PER_RADIUS * robot_radius(model, data)
    camera.azimuth = _SIDE_AZIMUTH
    camera.elevation = _SIDE_ELEVATION
    return camera


def drawing_model(model: Any) -> Any:
    """A copy of ``model`` to draw frames from: the planes of the world body drawn
    ``FLOOR_SCALE`` times wider, their texture repeated as many times more (same checkers)."""
    import mujoco

    drawn = copy.deepcopy(model)
    planes = (drawn.geom_type == mujoco.mjtGeom.mjGEOM_PLANE) & (drawn.geom_bodyid == 0)
    for geom in np.flatnonzero(planes):
        drawn.geom_size[geom, :2] *= FLOOR_SCALE
        material = drawn.geom_matid[geom]
        if material >= 0 and not drawn.mat_texuniform[material]:
            drawn.mat_texrepeat[material] *= FLOOR_SCALE
    return drawn


class MujocoFrames:
    """RGB frames [height, width, 3] (uint8) of ``data``, a simulation of ``model``, through
    ``aim_film_camera``'s camera, drawn with ``drawing_model(model)``. The OpenGL context is
    made when the first frame is drawn."""

    def __init__(self, model: Any, data: Any, width: int, height: int):
        self.model, self.data = drawing_model(model), data
        self.width, self.height = width, height
        self._viewer: Any = None

    def render(self) -> np.ndarray:
        """The current frame [height, width, 3]."""
        if self._viewer is None:
            from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

            # the offscreen buffer is the model's own (640x480 unless the model says otherwise)
            visual = self.model.vis.global_
            visual.offwidth = max(visual.offwidth, self.width)
            visual.offheight = max(visual.offheight, self.height)
            self._viewer = OffScreenViewer(self.model, self.data, self.width, self.height)
            aim_film_camera(self._viewer.cam, self.model, self.data)
        # one context is current at a time: films of several environments take turns
        self._viewer.make_context_current()
        # camera_id=None: the viewer's camera as aimed above
        return np.array(self._viewer.render(render_mode="rgb_array", camera_id=None))

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            # dropped now: a closed viewer that is collected later frees the OpenGL context
            # that is current then, another film's
            self._viewer = None
