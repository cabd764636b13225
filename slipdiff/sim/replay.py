"""Replay a joint trajectory through the position actuators and record what happened.

Frame t is what is observed at time t / fps; the command issued after observing it, action[t], is the
target the arm and fingers reach at frame t + 1 (the behaviour-cloning convention). A path of targets
q (T, 7) with q[0] where the robot stands is therefore the same thing as the first state and the
actions q[1:] (`actions_from_targets`, `targets_from_actions`), and replaying either gives the same
rollout. Between two frames the arm's targets are interpolated linearly at every physics step, with
the path's velocity fed forward (a position actuator pulls with kp (ctrl - q) - kv qdot, so the
target is led by kv/kp times the desired velocity; without it the arm lags by centimetres); the
fingers get the commanded half-opening each. Recorded per frame: object and TCP poses, the 9 joint
positions, and which finger pads touch the object (and where).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numba
import numpy as np

from .culling import FrustumCulling
from .scene import Scene

SETTLE = 0.3  # s of physics before the first step, so the object rests on the table
OBJECT = 2  # the object's role in `_geom_roles` (0 and 1: the fingers')


@dataclass
class Rollout:
    object_poses: np.ndarray  # (T, 4, 4)
    tcp_poses: np.ndarray  # (T, 4, 4)
    qpos: np.ndarray  # (T, 9): 7 arm joints, 2 fingers
    touching: np.ndarray  # (T, 2) bool: left / right finger touches the object
    contact_points: np.ndarray  # (T, 2, 3) world, mean contact point per finger (nan if none)
    contact_normals: np.ndarray  # (T, 2, 3) mean contact normal per finger, pointing into the finger
    images: dict = field(default_factory=dict)  # camera name -> (T, H, W, 3) uint8, when rendered
    image_frames: np.ndarray | None = None  # the frames `images` holds, where not every frame was rendered


def _set_initial(scene: Scene, q0: np.ndarray, opening0: float) -> None:
    m, d = scene.model, scene.data
    d.qpos[scene.arm_qpos] = q0
    d.qpos[scene.finger_qpos] = opening0 / 2
    d.ctrl[:7] = q0
    d.ctrl[7:9] = opening0 / 2
    mujoco.mj_forward(m, d)


def _finger_contacts(scene: Scene, role: np.ndarray):
    """Per finger: whether a pad touches the object, the mean contact point and the mean contact
    normal (pointing into the finger), from MuJoCo's contact arrays; role: `_geom_roles`."""
    touching = np.zeros(2, bool)
    points = np.full((2, 3), np.nan)
    normals = np.full((2, 3), np.nan)
    if scene.data.ncon:
        contacts = scene.data.contact
        _finger_contacts_loop(contacts.geom1, contacts.geom2, contacts.pos, contacts.frame, role, touching, points, normals)
    return touching, points, normals


# one loop over the contacts (numba), compiled on import for MuJoCo's contact fields (strided views of
# its contact structs): 18 against 88 us a frame for the NumPy steps it replaced (scratch)
@numba.njit("void(int32[:], int32[:], float64[:, :], float64[:, :], int64[::1], boolean[::1], float64[:, ::1], float64[:, ::1])",
            cache=True, nogil=True)
def _finger_contacts_loop(geom1, geom2, pos, frame, role, touching, points, normals):
    for k in range(2):
        count = 0
        point, normal = np.zeros(3), np.zeros(3)
        for i in range(len(geom1)):
            role1, role2 = role[geom1[i]], role[geom2[i]]
            if (role1 == k and role2 == OBJECT) or (role2 == k and role1 == OBJECT):
                sign = 1.0 if role2 == k else -1.0  # the frame's normal points from geom1 to geom2
                count += 1
                for j in range(3):
                    point[j] += pos[i, j]
                    normal[j] += sign * frame[i, j]
        if count:
            touching[k] = True
            length = max(math.sqrt(normal[0] ** 2 + normal[1] ** 2 + normal[2] ** 2), 1e-12)
            for j in range(3):
                points[k, j] = point[j] / count
                normals[k, j] = normal[j] / length


def _geom_roles(scene: Scene) -> np.ndarray:
    """Per geom: 0 or 1 for the left or right finger's, OBJECT for the object's, -1 for any other."""
    role = np.full(scene.model.ngeom, -1)
    role[list(scene.object_geoms)] = OBJECT
    for k, fingers in enumerate(scene.finger_geoms):
        role[list(fingers)] = k
    return role


def actions_from_targets(q: np.ndarray, finger_targets: np.ndarray) -> np.ndarray:
    """(T, 9) actions of a target path q (T, 7), fingers (T,): action[t] = the targets of frame t + 1
    (7 joints, then each finger's), the last one held."""
    targets = np.concatenate([q, np.repeat(np.asarray(finger_targets)[:, None], 2, 1)], 1)
    return np.concatenate([targets[1:], targets[-1:]])


def targets_from_actions(state0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The target path (q (T, 7), per-finger targets (T,)) that starts at the observed state0 (9,) and
    then follows actions (T, 9); the inverse of `actions_from_targets`."""
    targets = np.concatenate([np.asarray(state0, np.float64)[None], np.asarray(actions[:-1], np.float64)])
    return targets[:, :7], targets[:, 7:].mean(1)


def run(scene: Scene, q0: np.ndarray, finger0: float, steps: int, command, *, fps: float,
        renderer: mujoco.Renderer | None = None, cameras: tuple[str, ...] = (),
        image_frames: np.ndarray | None = None) -> Rollout:
    """Run `steps` frames from the arm at q0 (7,) and the fingers at finger0 each, and record every
    frame (frame 0 after the object has settled). command(t, rollout) gives the targets (q (7,),
    per-finger target) reached at frame t, knowing frames 0 .. t - 1 of the rollout: a fixed path
    (`replay`) or a policy that observes as it goes (`slipdiff.policy`). With a renderer, each of
    `cameras` is rendered into `Rollout.images`, each frame without the geoms outside its view
    (`culling`): every frame, or only those in `image_frames` (increasing), which rendering does not
    change (the physics runs the same)."""
    m, d = scene.model, scene.data
    _set_initial(scene, q0, 2 * finger0)
    for _ in range(int(round(SETTLE / m.opt.timestep))):
        mujoco.mj_step(m, d)
    substeps = max(1, int(round(1.0 / (fps * m.opt.timestep))))
    lead = -m.actuator_biasprm[:7, 2] / m.actuator_gainprm[:7, 0]  # kv / kp
    ramp = np.arange(1, substeps + 1, dtype=np.float64)[:, None]  # the substeps' shares of the way, times substeps
    out = Rollout(np.zeros((steps, 4, 4)), np.zeros((steps, 4, 4)), np.zeros((steps, 9)), np.zeros((steps, 2), bool),
                  np.zeros((steps, 2, 3)), np.zeros((steps, 2, 3)))
    # each camera renders straight into its (T, H, W, 3) array, or (len(image_frames), H, W, 3)
    row = np.arange(steps) if image_frames is None else np.full(steps, -1)  # frame -> its row of the images; -1: none
    if image_frames is not None:
        row[np.asarray(image_frames)] = np.arange(len(image_frames))
    frames = ({c: np.empty((int((row >= 0).sum()), renderer.height, renderer.width, 3), np.uint8) for c in cameras}
              if renderer is not None else {})
    culling = FrustumCulling(m, cameras, renderer.width, renderer.height) if frames else None
    previous = np.asarray(q0, np.float64)
    role = _geom_roles(scene)
    for t in range(steps):
        if t:  # the command issued after frame t - 1
            target, finger = command(t, out)
            target = np.asarray(target, np.float64)
            d.ctrl[7:9] = finger
            velocity = (target - previous) * fps
            for ctrl in previous + (target - previous) * ramp / substeps + lead * velocity:  # (substeps, 7)
                d.ctrl[:7] = ctrl
                mujoco.mj_step(m, d)
            previous = target
        out.object_poses[t] = scene.object_pose()
        out.tcp_poses[t] = scene.tcp_pose()
        out.qpos[t, :7] = d.qpos[scene.arm_qpos]
        out.qpos[t, 7:] = d.qpos[scene.finger_qpos]
        out.touching[t], out.contact_points[t], out.contact_normals[t] = _finger_contacts(scene, role)
        for camera, images in frames.items() if row[t] >= 0 else ():
            culling.update_scene(renderer, d, camera)
            renderer.render(out=images[row[t]])
    out.images = frames
    out.image_frames = None if image_frames is None or not frames else np.asarray(image_frames)
    return out


def replay(scene: Scene, q: np.ndarray, finger_targets: np.ndarray, *, fps: float, **options) -> Rollout:
    """Run the target path q (T, 7) with per-finger targets (T,) at `fps` from q[0] (see `run`)."""
    return run(scene, q[0], finger_targets[0], len(q), lambda t, _: (q[t], finger_targets[t]), fps=fps, **options)


def replay_actions(scene: Scene, state0: np.ndarray, actions: np.ndarray, *, fps: float, **options) -> Rollout:
    """Replay recorded actions (T, 9) open loop from the observed first state (9,)."""
    q, fingers = targets_from_actions(state0, actions)
    return replay(scene, q, fingers, fps=fps, **options)
