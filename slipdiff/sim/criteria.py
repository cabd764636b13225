"""Success of a pick-and-place rollout, exactly as the paper counts it, with a cause for every failure.

Success: the closed hand touches the object with both pads near the intended contacts and with
contact normals inside the friction cones (force closure for a two-finger pinch with friction), the
object is lifted 20 cm without slipping in the hand, carried without slipping, and placed within 2 cm
of the target position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import FRICTION

LIFT_HEIGHT = 0.20  # m
LIFT_TOLERANCE = 0.01  # the lift counts from 19 cm
SLIP_TRANSLATION = 0.01  # m: object pose in the hand may move this much
SLIP_ROTATION = 0.1  # rad
PLACEMENT_TOLERANCE = 0.02  # m
CONTACT_TOLERANCE = 0.015  # m from the intended contact point
CAUSES = ("ik", "collision", "no_force_closure", "slip_lift", "slip_transport", "placement", "other")


@dataclass
class Phases:
    """Step indices that end the phases of a pick-and-place timeline."""

    closed: int  # the hand has closed on the object
    lifted: int  # the lift is done
    lowered: int  # the object is on the table at the goal, still held
    end: int


@dataclass
class Verdict:
    success: bool
    cause: str | None
    figures: dict


def _relative(tcp: np.ndarray, obj: np.ndarray) -> np.ndarray:
    return np.linalg.inv(tcp) @ obj


def _moved(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    angle = float(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), angle


def judge(rollout, phases: Phases, contacts_object: np.ndarray, goal_pose: np.ndarray, centre: np.ndarray,
          friction: float = FRICTION) -> Verdict:
    """Judge a rollout.

    contacts_object: (2, 3) intended contacts (+y finger, -y finger) in the object frame; centre: the
    object's centre in its frame, whose distance to its goal position is the placement error.
    """
    c = phases.closed
    figures = {}
    obj_c, tcp_c = rollout.object_poses[c], rollout.tcp_poses[c]
    intended = contacts_object @ obj_c[:3, :3].T + obj_c[:3, 3]
    touching = rollout.touching[c]
    figures["pads_touching"] = int(touching.sum())
    if not touching.all():
        return Verdict(False, "no_force_closure", figures)
    distance = np.linalg.norm(rollout.contact_points[c] - intended, axis=1)
    closing = tcp_c[:3, 1]  # +y: from the -y finger towards the +y finger
    # A pad's contact normal points into that finger: +y for the left, -y for the right.
    cones = [np.arccos(np.clip(rollout.contact_normals[c, 0] @ closing, -1, 1)),
             np.arccos(np.clip(-rollout.contact_normals[c, 1] @ closing, -1, 1))]
    figures["contact_offset_m"] = float(distance.max())
    figures["cone_angle_deg"] = float(np.degrees(max(cones)))
    if distance.max() > CONTACT_TOLERANCE or max(cones) > np.arctan(friction):
        return Verdict(False, "no_force_closure", figures)
    in_hand = [_relative(rollout.tcp_poses[t], rollout.object_poses[t]) for t in (c, phases.lifted, phases.lowered)]
    lift = rollout.object_poses[phases.lifted, 2, 3] - obj_c[2, 3]
    slip_t, slip_r = _moved(in_hand[0], in_hand[1])
    figures.update(lift_m=float(lift), slip_lift_m=slip_t, slip_lift_rad=slip_r)
    if lift < LIFT_HEIGHT - LIFT_TOLERANCE or slip_t > SLIP_TRANSLATION or slip_r > SLIP_ROTATION:
        return Verdict(False, "slip_lift", figures)
    slip_t, slip_r = _moved(in_hand[1], in_hand[2])
    figures.update(slip_transport_m=slip_t, slip_transport_rad=slip_r)
    if slip_t > SLIP_TRANSLATION or slip_r > SLIP_ROTATION:
        return Verdict(False, "slip_transport", figures)
    final = rollout.object_poses[phases.end]
    error = float(np.linalg.norm((final[:3, :3] - goal_pose[:3, :3]) @ centre + final[:3, 3] - goal_pose[:3, 3]))
    angle = _moved(final, goal_pose)[1]
    figures.update(placement_error_m=error, placement_angle_rad=angle)
    if error > PLACEMENT_TOLERANCE:
        return Verdict(False, "placement", figures)
    return Verdict(True, None, figures)
