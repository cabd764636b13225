"""Whole-robot collision check of a planned path, before any simulation, with MuJoCo's own collision
detection on the scene.

Every frame of the path is posed kinematically (the arm at its joint targets, the fingers at their
targets, the object on its planned path) and every contact of a robot geom (each arm link, the hand,
the fingers) with the object or the table deeper than DEPTH is a collision, named by its link. The
fingers touching the object while they grip it (closing, holding, releasing) are the grasp, not a
collision; the palm touching it is.

Only what the check asks about is computed: the poses (`mj_kinematics`) and the contacts
(`mj_collision`), not the rest of `mj_fwdPosition` (inertia, constraints), and, while it runs, the
object and the table do not touch each other (their contact types cleared; the robot still meets
both): the object resting on the table made most of a frame's contacts, and none of them counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .scene import Scene

DEPTH = 0.001  # m of penetration before a touch counts


@dataclass
class Collision:
    frame: int
    link: str  # the robot body, e.g. panda_link5 or panda_hand
    other: str  # "object" or "table"
    depth: float  # m


def robot_collision(scene: Scene, q: np.ndarray, fingers: np.ndarray, object_poses: np.ndarray,
                    gripping: np.ndarray) -> Collision | None:
    """The first frame where a robot link meets the object or the table, or None.

    q (T, 7) joint targets, fingers (T,) per-finger targets, object_poses (T, 4, 4) the planned object
    path, gripping (T,) bool: frames in which the fingers hold the object by design.
    """
    m = scene.model
    table = m.geom("table").id
    robot = np.array([m.body(m.geom_bodyid[g]).name.startswith("panda") for g in range(m.ngeom)])
    contype = m.geom_contype.copy()
    m.geom_contype[~robot] = 0  # a pair touches where one's type meets the other's affinity: the robot's types only
    try:
        return _first_collision(scene, q, fingers, object_poses, gripping, robot, table)
    finally:
        m.geom_contype[:] = contype


def _first_collision(scene, q, fingers, object_poses, gripping, robot, table) -> Collision | None:
    m = scene.model
    d = mujoco.MjData(m)
    finger = set().union(*scene.finger_geoms)
    lo, hi = m.jnt_range[m.joint("panda_finger_joint1").id]
    quat = np.zeros(4)
    for t in range(len(q)):
        d.qpos[scene.arm_qpos] = q[t]
        d.qpos[scene.finger_qpos] = np.clip(fingers[t], lo, hi)
        a = scene.object_qpos
        d.qpos[a:a + 3] = object_poses[t, :3, 3]
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(object_poses[t, :3, :3]).ravel())
        d.qpos[a + 3:a + 7] = quat
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        contacts = d.contact
        geom1, geom2 = contacts.geom1, contacts.geom2
        robot1 = robot[geom1]
        for i in np.flatnonzero((contacts.dist <= -DEPTH) & (robot1 != robot[geom2])):  # a robot geom and another
            link, other = (geom1[i], geom2[i]) if robot1[i] else (geom2[i], geom1[i])
            if other in scene.object_geoms:
                if gripping[t] and link in finger:
                    continue
                name = "object"
            elif other == table:
                name = "table"
            else:
                continue
            return Collision(t, m.body(m.geom_bodyid[link]).name, name, float(-contacts.dist[i]))
    return None
