"""The judge: an ideal rollout passes, and each criterion has a rollout that only it rejects.

The rollouts are made by hand (no simulation): the object sits at its start, is held rigidly in the
hand from closing to the release, rises 20 cm, is carried to the goal and left there. Each test
spoils one thing in one frame of the held phase (or at the end), where a judge that looked only at a
few frames, or lacked that criterion, would let it pass.
"""

from dataclasses import replace

import numpy as np
import pytest
import roma
import torch

from slipdiff.sim.criteria import PLACEMENT_ANGLE, SETTLED, Phases, judge, phases_from_heights
from slipdiff.sim.replay import Rollout

PHASES = Phases(closed=100, lifted=140, lowered=240, end=299)
CONTACTS = np.array([[0.0, 0.02, 0.03], [0.0, -0.02, 0.03]])  # object frame, +y pad then -y pad
CENTRE = np.array([0.0, 0.0, 0.03])


def _pose(xyz, yaw=0.0, axis=(0.0, 0.0, 1.0), angle=None):
    T = np.eye(4)
    rotvec = np.asarray(axis, float) * (yaw if angle is None else angle)
    T[:3, :3] = roma.rotvec_to_rotmat(torch.as_tensor(rotvec)).numpy()
    T[:3, 3] = xyz
    return T


START, GOAL = _pose([0.5, -0.15, 0.0]), _pose([0.5, 0.15, 0.0], yaw=0.5)
IN_HAND = np.linalg.inv(_pose([0.0, 0.0, 0.03]))  # the object in the TCP frame: the TCP at its centre


def ideal() -> Rollout:
    T = PHASES.end + 1
    objects = np.repeat(START[None], T, 0)
    c, lifted, lowered = PHASES.closed, PHASES.lifted, PHASES.lowered
    up = _pose([0.0, 0.0, 0.2])
    for t in range(c, lowered + 1):
        if t <= lifted:
            s = (t - c) / (lifted - c)
            objects[t] = _pose([0.0, 0.0, 0.2 * s]) @ START
        elif t <= lowered - 20:
            s = (t - lifted) / (lowered - 20 - lifted)
            a, b = up @ START, up @ GOAL
            objects[t] = _pose(a[:3, 3] + s * (b[:3, 3] - a[:3, 3]), yaw=0.5 * s)
        else:
            s = (t - lowered + 20) / 20
            objects[t] = _pose([0.0, 0.0, 0.2 * (1 - s)]) @ GOAL
    objects[lowered + 1:] = GOAL
    tcp = objects @ np.linalg.inv(IN_HAND)
    touching = np.zeros((T, 2), bool)
    touching[c:lowered + 1] = True
    points = np.einsum("tij,kj->tki", objects[:, :3, :3], CONTACTS) + objects[:, None, :3, 3]
    normals = np.stack([tcp[:, :3, 1], -tcp[:, :3, 1]], 1)  # into each finger: along the closing axis
    qpos = np.zeros((T, 9))
    return Rollout(objects, tcp, qpos, touching, points, normals)


def _verdict(rollout, friction=1.0):
    return judge(rollout, PHASES, CONTACTS, GOAL, CENTRE, friction)


def _tilt_normal(rollout, frame, degrees):
    tcp = rollout.tcp_poses[frame]
    n = np.cos(np.radians(degrees)) * tcp[:3, 1] + np.sin(np.radians(degrees)) * tcp[:3, 2]
    rollout.contact_normals[frame, 0] = n


def test_the_ideal_rollout_succeeds():
    verdict = _verdict(ideal())
    assert verdict.success, verdict
    f = verdict.figures
    assert f["lift_m"] == pytest.approx(0.2) and f["placement_error_m"] < 1e-9 and f["placement_angle_rad"] < 1e-9
    assert f["contact_offset_m"] < 1e-9 and f["cone_angle_deg"] < 1e-6 and f["held_frames_touching"] == "141/141"


def test_a_pad_that_lets_go_in_the_middle_of_the_carry_fails_force_closure():
    r = ideal()
    r.touching[190, 1] = False
    verdict = _verdict(r)
    assert verdict.cause == "no_force_closure" and verdict.figures["lost_contact_frame"] == 190


def test_pads_far_from_the_mapped_contacts_fail_force_closure():
    r = ideal()
    r.contact_points[PHASES.closed:, 0] += [0.0, 0.0, 0.02]  # 2 cm above the mapped contact
    assert _verdict(r).cause == "no_force_closure"


def test_a_contact_normal_outside_the_friction_cone_in_one_held_frame_fails_force_closure():
    r = ideal()
    _tilt_normal(r, 200, 50.0)  # arctan(1.0) = 45 degrees
    verdict = _verdict(r)
    assert verdict.cause == "no_force_closure" and verdict.figures["cone_angle_deg"] == pytest.approx(50.0)


def test_the_cone_is_the_friction_that_runs():
    r = ideal()
    _tilt_normal(r, 200, 35.0)
    assert _verdict(r, friction=1.0).success  # within arctan(1.0) = 45 degrees
    assert _verdict(r, friction=0.5).cause == "no_force_closure"  # beyond arctan(0.5) = 26.6 degrees


def test_a_short_lift_fails():
    r = ideal()
    held = slice(PHASES.closed + 1, PHASES.lowered + 1)
    low = np.minimum(r.object_poses[held, 2, 3], 0.15)  # it never rises above 15 cm
    r.tcp_poses[held, 2, 3] += low - r.object_poses[held, 2, 3]
    r.object_poses[held, 2, 3] = low
    verdict = _verdict(r)
    assert verdict.cause == "slip_lift" and verdict.figures["lift_m"] == pytest.approx(0.15)


def test_a_lift_that_reaches_its_height_late_counts():
    r = ideal()
    late = slice(PHASES.lifted - 5, PHASES.lifted + 1)  # 5 frames behind at the end of the lift
    r.tcp_poses[late, 2, 3] -= 0.02
    r.object_poses[late, 2, 3] -= 0.02
    assert _verdict(r).success


def test_slipping_in_the_hand_during_the_lift_fails_even_if_it_comes_back():
    r = ideal()
    r.object_poses[120] = r.object_poses[120] @ _pose([0.0, 0.0, -0.02])  # 2 cm down the pinch, then back
    verdict = _verdict(r)
    assert verdict.cause == "slip_lift" and verdict.figures["slip_lift_m"] == pytest.approx(0.02)


def test_turning_in_the_hand_during_the_carry_fails_even_if_it_comes_back():
    r = ideal()
    r.object_poses[190] = r.object_poses[190] @ _pose([0.0, 0.0, 0.0], axis=(0.0, 1.0, 0.0), angle=0.2)
    verdict = _verdict(r)
    assert verdict.cause == "slip_transport" and verdict.figures["slip_transport_rad"] == pytest.approx(0.2)


def test_placed_three_centimetres_off_fails():
    r = ideal()
    r.object_poses[PHASES.end] = _pose([0.03, 0.0, 0.0]) @ GOAL
    assert _verdict(r).cause == "placement"


def test_placed_at_the_right_spot_but_turned_fails():
    r = ideal()
    turned = GOAL.copy()
    turned[:3, :3] = GOAL[:3, :3] @ _pose([0, 0, 0], yaw=PLACEMENT_ANGLE + 0.05)[:3, :3]
    # keep the centre where the goal puts it: only the orientation is off
    turned[:3, 3] = GOAL[:3, 3] + GOAL[:3, :3] @ CENTRE - turned[:3, :3] @ CENTRE
    r.object_poses[PHASES.end] = turned
    verdict = _verdict(r)
    assert verdict.figures["placement_error_m"] < 1e-9 and verdict.cause == "placement"


def test_the_judge_reads_the_phases_it_is_given():
    r = ideal()
    r.touching[PHASES.lowered + 5] = False  # the release has begun: letting go is fine there
    assert _verdict(r).success
    assert not judge(r, replace(PHASES, lowered=PHASES.lowered + 5), CONTACTS, GOAL, CENTRE).success


def _early(frames: int) -> Rollout:
    """The ideal rollout run `frames` frames ahead of the timeline (a policy keeps its own clock)."""
    r = ideal()
    ahead = [np.concatenate([x[frames:], np.repeat(x[-1:], frames, 0)]) for x in
             (r.object_poses, r.tcp_poses, r.qpos, r.touching, r.contact_points, r.contact_normals)]
    return Rollout(*ahead)


def test_the_phases_read_from_the_object_height_match_the_timeline():
    read = phases_from_heights(ideal().object_poses[:, 2, 3])
    assert read.closed == PHASES.closed and read.end == PHASES.end
    assert read.lowered == PHASES.lowered - 1  # the last frame it is in the air: the hand may open once it is down
    assert PHASES.lifted - 3 <= read.lifted < PHASES.lifted  # at 95 % of the rise: 2 of its 40 frames before the top
    assert phases_from_heights(np.full(50, 0.03)) is None  # never lifted


def test_a_rollout_ahead_of_the_clock_is_judged_on_its_own_phases():
    r = _early(15)
    assert not _verdict(r).success  # on the expert's clock it has lifted before "closing"
    read = phases_from_heights(r.object_poses[:, 2, 3])
    assert read.closed == PHASES.closed - 15
    verdict = judge(r, read, CONTACTS, GOAL, CENTRE)
    assert verdict.success, verdict
    r.touching[read.closed + 30] = False  # and every criterion still holds on them
    assert judge(r, read, CONTACTS, GOAL, CENTRE).cause == "no_force_closure"


def test_a_hand_that_opens_as_the_part_touches_down_has_held_it():
    r = _early(15)
    z = r.object_poses[:, 2, 3]
    down = int(np.flatnonzero(z > z[-1] + SETTLED)[-1]) + 1  # the first frame the part is on the table
    r.touching[down:] = False  # the fingers open in that very frame
    assert judge(r, phases_from_heights(z), CONTACTS, GOAL, CENTRE).success
    r.touching[down - 1] = False  # but not while it is still in the air
    assert judge(r, phases_from_heights(z), CONTACTS, GOAL, CENTRE).cause == "no_force_closure"
