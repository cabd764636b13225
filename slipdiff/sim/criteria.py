"""Success of a pick-and-place rollout, as the paper counts it, with a cause for every failure.

The paper: "the gripper closes with force closure on the mapped contacts, lifts the object 20 cm
without slip, and places it within 2 cm of the target pose". Checked here over the whole held phase,
every frame from the end of closing to the start of the release:
- force closure (`no_force_closure`): both pads touch the object in every held frame, with contact
  normals inside the friction cones (arctan of the finger friction that the simulation runs) in
  every held frame, and at closing the pads touch within CONTACT_TOLERANCE of the mapped contacts;
- lift (`slip_lift`): while held, the object rises LIFT_HEIGHT (less LIFT_TOLERANCE) above where it
  sat at closing (its highest point in the held phase: a policy that lifts a few frames late lifts
  all the same), and in no frame of closing to the end of the lift does it move in the hand by more
  than SLIP_TRANSLATION or SLIP_ROTATION from where it sat at closing;
- transport (`slip_transport`): the same slip bound over the carry and the lowering;
- placement (`placement`): at the end its centre is within PLACEMENT_TOLERANCE of the goal's and
  its orientation within PLACEMENT_ANGLE of the goal's (the paper says "the target pose" and gives
  no angle; this one is ours).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import FRICTION

LIFT_HEIGHT = 0.20  # m
LIFT_TOLERANCE = 0.01  # the lift counts from 19 cm
SLIP_TRANSLATION = 0.01  # m: object pose in the hand may move this much from where it sat at closing
SLIP_ROTATION = 0.1  # rad
PLACEMENT_TOLERANCE = 0.02  # m
PLACEMENT_ANGLE = np.radians(10.0)  # rad, of the goal orientation
CONTACT_TOLERANCE = 0.015  # m from the intended contact point
PHASE_NAMES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")
CAUSES = ("ik", "collision", "no_force_closure", "slip_lift", "slip_transport", "placement", "other")


@dataclass
class Phases:
    """Frame indices that end the phases of a pick-and-place timeline."""

    closed: int  # the hand has closed on the object
    lifted: int  # the lift is done
    lowered: int  # the object is on the table at the goal, still held (the release starts after it)
    end: int


RISEN = 0.005  # m above where it started: the object has left the table
SETTLED = 0.003  # m above where it ends: the object is down at the goal


def phases_from_heights(z: np.ndarray) -> Phases | None:
    """The phases of a rollout that keeps no timeline of its own (a policy's, a recorded one), read
    from the object's height in each frame: closed in the last frame before it rises RISEN above
    where it started, lifted when it first reaches 95 % of its highest rise, lowered in the last
    frame it is more than SETTLED above where it ends (the last frame it is surely held: a hand may
    open as soon as the part is down). None when it never rises."""
    rising = np.flatnonzero(z > z[0] + RISEN)
    if rising.size == 0:
        return None
    closed = max(int(rising[0]) - 1, 0)
    lifted = int(np.flatnonzero(z >= z[0] + 0.95 * (z.max() - z[0]))[0])
    above = np.flatnonzero(z > z[-1] + SETTLED)
    lowered = int(above[-1]) if above.size else lifted
    return Phases(closed=closed, lifted=lifted, lowered=max(lowered, lifted), end=len(z) - 1)


@dataclass
class Verdict:
    success: bool
    cause: str | None
    figures: dict


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angles (rad) of rotation matrices (..., 3, 3)."""
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1))


def cone_angles(rollout, frames: np.ndarray) -> np.ndarray:
    """(F, 2) angles between each pad's contact normal and the closing axis (nan where it does not touch).

    A pad's contact normal points into that finger: +y of the TCP for the left (+y) pad, -y for the right.
    """
    closing = rollout.tcp_poses[frames, :3, 1]
    left = np.einsum("fi,fi->f", rollout.contact_normals[frames, 0], closing)
    right = -np.einsum("fi,fi->f", rollout.contact_normals[frames, 1], closing)
    return np.arccos(np.clip(np.stack([left, right], 1), -1, 1))


def in_hand_motion(rollout, reference: int, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far (m, rad) the object's pose in the hand moved in each of `frames` from frame `reference`."""
    rel = np.linalg.inv(rollout.tcp_poses[frames]) @ rollout.object_poses[frames]
    ref = np.linalg.inv(rollout.tcp_poses[reference]) @ rollout.object_poses[reference]
    d = np.linalg.inv(ref) @ rel
    return np.linalg.norm(rel[:, :3, 3] - ref[:3, 3], axis=1), rotation_angle(d[:, :3, :3])


def judge(rollout, phases: Phases, contacts_object: np.ndarray, goal_pose: np.ndarray, centre: np.ndarray,
          friction: float = FRICTION) -> Verdict:
    """Judge a rollout.

    contacts_object: (2, 3) intended contacts (+y finger, -y finger) in the object frame (None: no
    intended contacts, as for a policy's grasp of a new object); centre: the
    object's centre in its frame, whose distance to its goal position is the placement error;
    friction: the finger friction the rollout ran with (its arctan is the cone's half-angle).
    """
    c = phases.closed
    held = np.arange(c, phases.lowered + 1)
    figures = {}
    touching = rollout.touching[held].all(1)
    figures["pads_touching"] = int(rollout.touching[c].sum())
    figures["held_frames_touching"] = f"{int(touching.sum())}/{len(held)}"
    if not touching.all():
        figures["lost_contact_frame"] = int(held[np.argmin(touching)])
        return Verdict(False, "no_force_closure", figures)
    obj_c = rollout.object_poses[c]
    offset = 0.0
    if contacts_object is not None:  # None: a policy's own grasp on a shape with no mapped contacts
        intended = contacts_object @ obj_c[:3, :3].T + obj_c[:3, 3]
        offset = float(np.linalg.norm(rollout.contact_points[c] - intended, axis=1).max())
    cones = cone_angles(rollout, held).max(1)
    figures.update(contact_offset_m=offset, cone_angle_deg=float(np.degrees(cones.max())),
                   friction=friction, cone_limit_deg=float(np.degrees(np.arctan(friction))))
    if offset > CONTACT_TOLERANCE or cones.max() > np.arctan(friction):
        return Verdict(False, "no_force_closure", figures)
    lifting = np.arange(c, phases.lifted + 1)
    slip_t, slip_r = in_hand_motion(rollout, c, lifting)
    lift = rollout.object_poses[held, 2, 3].max() - obj_c[2, 3]
    figures.update(lift_m=float(lift), slip_lift_m=float(slip_t.max()), slip_lift_rad=float(slip_r.max()))
    if lift < LIFT_HEIGHT - LIFT_TOLERANCE or slip_t.max() > SLIP_TRANSLATION or slip_r.max() > SLIP_ROTATION:
        return Verdict(False, "slip_lift", figures)
    carrying = np.arange(phases.lifted, phases.lowered + 1)
    slip_t, slip_r = in_hand_motion(rollout, c, carrying)
    figures.update(slip_transport_m=float(slip_t.max()), slip_transport_rad=float(slip_r.max()))
    if slip_t.max() > SLIP_TRANSLATION or slip_r.max() > SLIP_ROTATION:
        return Verdict(False, "slip_transport", figures)
    final = rollout.object_poses[phases.end]
    error = float(np.linalg.norm((final[:3, :3] - goal_pose[:3, :3]) @ centre + final[:3, 3] - goal_pose[:3, 3]))
    angle = float(rotation_angle(goal_pose[:3, :3].T @ final[:3, :3]))
    figures.update(placement_error_m=error, placement_angle_rad=angle)
    if error > PLACEMENT_TOLERANCE or angle > PLACEMENT_ANGLE:
        return Verdict(False, "placement", figures)
    return Verdict(True, None, figures)
