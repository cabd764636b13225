"""View-frustum culling for the cameras: each render leaves out the geoms that lie wholly outside the
camera's view.

Mesa's software renderer pays for every geom it is handed, seen or not, and MuJoCo hands it every geom
of the drawn groups. The wrist camera, on the hand, sees the fingers, the object and the table, and
rarely any arm link, yet the arm links it did not see took about half of its frame's time (1.45
against 0.77 ms with them hidden, a scratch measurement; `benchmarks/episode_cost.py` prints the
cameras' cost with and without the culling). A geom is left out when its bounding sphere (MuJoCo's
`geom_rbound`, about the geom's frame) lies wholly beyond one of the four side planes of the view or
behind the camera: such a geom draws no pixel, so every frame comes out the same, pixel for pixel.

A far camera (`scene.FAR_CAMERAS`) draws the object's far surface, where the scene has one (the same
surface through fewer triangles), in place of its surface: those frames differ from the full surface's
by what the decimation changes, which the far camera is too far away to show (`scene.FAR_CAMERA_FACES`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from .scene import FAR_CAMERAS

HIDDEN_GROUP = 5  # a geom group no camera draws (they draw 0-2), for the length of one scene update
MARGIN = 1e-3  # m added to every bounding sphere: a sphere that grazes the view's edge is drawn


class FrustumCulling:
    """Scene updates for `cameras` of `model` rendered at width x height that leave out what each camera
    cannot see (see the module notes)."""

    def __init__(self, model: mujoco.MjModel, cameras, width: int, height: int):
        self.model = model
        self.groups = model.geom_group.copy()  # every geom's own group, put back after each update
        # those a camera draws that have a finite bounding sphere (MuJoCo's is 0 for a plane)
        self.tested = (model.geom_group <= 2) & (model.geom_rbound > 0)
        self.radius = model.geom_rbound + MARGIN
        # the far cameras draw the object's far surface, where the scene has one, in place of its surface
        near, far = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("object_surface", "object_surface_far"))
        self.swaps = {camera: (near, far) for camera in cameras if camera in FAR_CAMERAS and min(near, far) >= 0}
        self.option, self.perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
        self.views = {}
        for camera in cameras:
            k = model.camera(camera).id
            half = np.radians(model.cam_fovy[k]) / 2  # MuJoCo's fovy is vertical
            half_width = np.arctan(np.tan(half) * width / height)
            # a point p of the camera's frame (x right, y up, looking along -z) is beyond a side of the
            # view by p @ planes: behind the camera, right, left, above, below
            cx, sx, cy, sy = np.cos(half_width), np.sin(half_width), np.cos(half), np.sin(half)
            planes = np.array([[0, cx, -cx, 0, 0], [0, 0, 0, cy, -cy], [1, sx, sx, sy, sy]], np.float64)
            view = mujoco.MjvCamera()
            view.type, view.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, k
            self.views[camera] = (k, planes, view)

    def outside(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """The geoms wholly outside `camera`'s view in the state `data` (ids)."""
        k, planes, _ = self.views[camera]
        to_view = data.cam_xmat[k].reshape(3, 3) @ planes  # world offsets from the camera -> beyond each side
        beyond = ((data.geom_xpos - data.cam_xpos[k]) @ to_view).max(axis=1)
        return np.flatnonzero((beyond > self.radius) & self.tested)

    def update_scene(self, renderer: mujoco.Renderer, data: mujoco.MjData, camera: str) -> None:
        """`renderer.update_scene(data, camera)` without the geoms outside the camera's view, and with
        the object's far surface in place of its surface for a far camera."""
        groups = self.groups.copy()
        groups[self.outside(data, camera)] = HIDDEN_GROUP
        if camera in self.swaps:
            near, far = self.swaps[camera]
            if groups[near] != HIDDEN_GROUP:  # the far surface where the surface is in view
                groups[far] = 0
            groups[near] = HIDDEN_GROUP
        self.model.geom_group[:] = groups
        try:
            mujoco.mjv_updateScene(self.model, data, self.option, self.perturb, self.views[camera][2],
                                   mujoco.mjtCatBit.mjCAT_ALL, renderer.scene)
        finally:
            self.model.geom_group[:] = self.groups
