"""Source demonstrations: the grasp planner, the scripted expert in MuJoCo, and the Demo file."""

import re

import numpy as np
import pytest
import torch
import trimesh

from slipdiff import prepare
from slipdiff.correspondence import map_points
from slipdiff.demo import DEMO_CONTACT_MARGIN, Demo, object_points, record_demo, resting_turn, turned_to_rest
from slipdiff.errors import SlipdiffError
from slipdiff.objects import load_object
from slipdiff.pipeline import Source, _load
from slipdiff.realmeshes import real_sources
from slipdiff.grasp import (MAX_NORMAL_ANGLE, TABLE_CLEARANCE, THIN_PART_CLEARANCE, antipodal_grasps, clear_of_table,
                           hand_collides, lowest_hand_point)
from slipdiff.sim.criteria import CONTACT_TOLERANCE, LIFT_HEIGHT, PLACEMENT_TOLERANCE


def test_antipodal_grasps_on_a_box_pinch_opposite_faces():
    box = trimesh.creation.box([0.03, 0.05, 0.04])
    box.apply_translation([0, 0, 0.02])
    grasps = antipodal_grasps(box, table_height=0.0)
    assert grasps
    for g in grasps[:10]:
        assert min(abs(g.width - 0.03), abs(g.width - 0.05)) < 1e-4
        assert g.normal_angle <= MAX_NORMAL_ANGLE
        assert not hand_collides(box.sample(3000), g.pose, g.width + 0.01, sweep=0.1)
        assert abs(g.pose[2, 2] + 1) < 1e-4  # straight down onto a box
    assert all(a.score <= b.score for a, b in zip(grasps, grasps[1:]))


def test_a_tapered_block_is_pinched_across_faces_that_are_not_parallel():
    # plan view: a trapezoid whose sides are 10 degrees from the y axis either way (20 degrees from
    # parallel), 9 cm long so its ends are too far apart for the hand: only the sides can be pinched,
    # each within its cone of a closing axis between them, though no side is within 15 degrees of
    # facing the other straight on
    taper = np.tan(np.radians(10))
    outline = [(-0.02 + 0.045 * taper, -0.045), (0.02 - 0.045 * taper, -0.045),
               (0.02 + 0.045 * taper, 0.045), (-0.02 - 0.045 * taper, 0.045)]
    block = trimesh.convex.convex_hull([(x, y, z) for x, y in outline for z in (0.0, 0.03)])
    grasps = antipodal_grasps(block, table_height=0.0)
    assert grasps
    for g in grasps[:10]:
        assert g.normal_angle <= MAX_NORMAL_ANGLE
        assert abs(g.pose[:3, 1][0]) > np.cos(MAX_NORMAL_ANGLE)  # closing across the sides


def test_a_drafted_slab_is_pinched_level_across_its_sloping_sides():
    # a 1 cm slab, 4 x 9 cm, whose sides slope 5 degrees (drafted): closing straight in along a side's
    # normal runs 3.5 mm down across it, so every pair was tilted and the far contact low; levelled
    # closing meets the far side at the same height
    inset = 0.01 * np.tan(np.radians(5))
    corners = [(x * (0.02 - inset * z / 0.01), y * (0.045 - inset * z / 0.01), z)
               for x in (-1, 1) for y in (-1, 1) for z in (0.0, 0.01)]
    slab = trimesh.convex.convex_hull(corners)
    best = antipodal_grasps(slab, table_height=0.0)[0]
    assert abs(best.pose[2, 1]) < np.sin(np.radians(1)) and abs(best.contacts[0, 2] - best.contacts[1, 2]) < 1e-3
    assert abs(best.width - 0.04) < 2e-3 and best.normal_angle <= MAX_NORMAL_ANGLE


def _real_mesh(name: str):
    """A real mesh of the fetched collection, prepared as the main job prepares it."""
    return _load(next(s for s in real_sources(None) if s.name == name))[0]


def test_the_u_plate_is_pinched_across_both_arms_and_lifted():
    """CGAL's slotted u-plate: its sides slope 5 degrees, and no grasp across the whole plate was
    tried (the far contact came out below the fingertips' reach); the grasps found were across one
    arm of the U, and the plate pivoted out of them. Now it is held level across both arms."""
    mesh = _real_mesh("bracket_u_plate")
    demo = record_demo(mesh)  # raises unless the judge passed it
    assert demo.width > 0.05 and abs(demo.grasp[2, 1]) < np.sin(np.radians(1))
    assert demo.figures["lift_m"] >= LIFT_HEIGHT - 0.005 and demo.figures["placement_error_m"] < PLACEMENT_TOLERANCE


def test_a_gear_thinner_than_the_pads_reach_is_held_with_the_fingertips_lower():
    """SGI's fine gear is 5.5 mm thick: with the fingertips TABLE_CLEARANCE (4 mm) above the table the
    pads hold its top 1.5 mm and every grasp tried loses it while lifting; the search then tries the
    fingertips THIN_PART_CLEARANCE (2 mm) above it, where the first grasp holds."""
    mesh = _real_mesh("gear_fine_gear")
    demo = record_demo(mesh)
    assert demo.figures["table_clearance_m"] == THIN_PART_CLEARANCE
    assert demo.figures["lift_m"] >= LIFT_HEIGHT - 0.005 and demo.figures["placement_error_m"] < PLACEMENT_TOLERANCE


def test_a_bevel_gear_is_refused_for_the_teeth_in_front_of_every_pad():
    """SGI's side gear lies on a hub under bevelled teeth: at every contact tried another part of the
    gear stands in front of the pad, which the refusal says as such (not "nothing opposite")."""
    mesh = _real_mesh("gear_side_gear")
    with pytest.raises(SlipdiffError, match=r"gear_side_gear: no collision-free antipodal grasp") as refused:
        record_demo(mesh)
    assert str(refused.value).endswith("of the contacts tried: other material in front of the pad at the contact: 600")


def test_object_too_wide_for_the_hand_is_refused_with_a_reason():
    cube = trimesh.creation.box([0.12, 0.12, 0.12])
    mesh = prepare(cube, name="big_cube")
    mesh.units = "m"
    with pytest.raises(SlipdiffError, match="big_cube: no collision-free antipodal grasp fits the Franka hand") as refused:
        record_demo(mesh)
    # why the contacts tried were no grasps, most common first: here, the cube is wider than the hand
    assert re.search(r"of the contacts tried: wider than the hand opens: \d+, ", str(refused.value))
    # nothing was refused for the table's sake, so a lower margin is not tried: it would search the same grasps
    assert "too low" not in str(refused.value) and "2 mm" not in str(refused.value)


def test_scripted_demo_of_the_nut_lifts_and_places(nut_demo):
    mesh, demo = nut_demo
    assert demo.steps == 300 and demo.fps == 20
    assert demo.figures["lift_m"] >= LIFT_HEIGHT - 0.01
    assert demo.figures["placement_error_m"] <= PLACEMENT_TOLERANCE
    assert demo.figures["contact_offset_m"] <= DEMO_CONTACT_MARGIN * CONTACT_TOLERANCE  # variants inherit a margin
    assert demo.width <= 0.07
    # contacts are surface points of the canonical mesh
    points = torch.as_tensor(object_points(mesh))
    mapped = map_points(points[None], mesh.faces, torch.as_tensor(demo.contact_faces),
                        torch.as_tensor(demo.contact_barycentric))[0]
    assert torch.allclose(mapped, torch.as_tensor(demo.contact_points), atol=1e-9)
    # the object travelled with the hand: start and goal as planned
    assert np.linalg.norm(demo.object_poses[0][:2, 3] - demo.start_pose[:2, 3]) < 0.005
    assert np.linalg.norm(demo.object_poses[-1][:2, 3] - demo.goal_pose[:2, 3]) < 0.02
    assert demo.object_poses[demo.phases.lifted][2, 3] - demo.object_poses[0][2, 3] > 0.19


def test_demo_file_round_trip_and_corrupt_file(nut_demo, tmp_path):
    _, demo = nut_demo
    path = demo.save(tmp_path / "nut.npz")
    back = Demo.load(path)
    assert back.name == demo.name and back.phases == demo.phases
    assert np.array_equal(back.joints, demo.joints) and np.array_equal(back.contact_faces, demo.contact_faces)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a demo")
    with pytest.raises(SlipdiffError, match="not a slipdiff demo file"):
        Demo.load(bad)


def test_a_grasp_over_a_low_contact_moves_back_along_its_tilted_approach():
    tilt = np.radians(35)  # closing axis tilted like a plate's sloped side
    pose = np.eye(4)
    pose[:3, 1] = [0.0, np.cos(tilt), -np.sin(tilt)]
    pose[:3, 2] = [0.0, -np.sin(tilt), -np.cos(tilt)]
    pose[:3, 0] = np.cross(pose[:3, 1], pose[:3, 2])
    low = lowest_hand_point(pose, 0.02)
    raised = clear_of_table(pose, 0.01, low + 0.001)
    assert lowest_hand_point(raised, 0.02) == pytest.approx(low + 0.001 + TABLE_CLEARANCE)
    step = raised[:3, 3] - pose[:3, 3]
    assert np.linalg.norm(np.cross(step, pose[:3, 2])) < 1e-12 and step @ pose[:3, 2] < 0  # back along the approach
    assert clear_of_table(pose, 0.01, low - 1.0) is pose  # already clear
    assert clear_of_table(pose, 0.01, low + 0.02) is None  # the contacts would leave the pads


def test_points_in_fingers_match_the_fingers_collision_meshes():
    from slipdiff.grasp import finger_points, points_in_fingers

    from scipy.spatial import Delaunay

    opening = 0.03
    hulls = [Delaunay(side) for side in np.split(finger_points(opening), 2)]  # each finger's convex hull
    rng = np.random.default_rng(0)
    lo, hi = finger_points(opening).min(0) - 0.005, finger_points(opening).max(0) + 0.005
    points = rng.uniform(lo, hi, size=(4000, 3))
    inside = points_in_fingers(torch.as_tensor(points), torch.tensor(opening)).numpy()
    expected = (hulls[0].find_simplex(points) >= 0) | (hulls[1].find_simplex(points) >= 0)
    assert inside.sum() > 100 and (inside == expected).mean() > 0.999


def test_a_mesh_that_would_tip_over_is_refused_and_turned_into_the_pose_it_rests_in():
    box = trimesh.creation.box([0.04, 0.03, 0.02])
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30), [1, 0, 0]))
    mesh = prepare(box, name="tilted_box", remesh=None)
    mesh.units = "m"
    with pytest.raises(SlipdiffError, match="tilted_box: the mesh does not rest as it is oriented"):
        record_demo(mesh)
    turned, angle = turned_to_rest(mesh)
    assert angle == pytest.approx(30.0, abs=0.1)  # back onto the face it stood nearest to, not the side at 60
    extent = turned.vertices.max(0).values - turned.vertices.min(0).values
    assert sorted((extent / extent.max()).tolist()) == pytest.approx([0.5, 0.75, 1.0], abs=1e-6)  # flat on a face again
    assert "turned 30.0 degrees" in turned.repairs[-1]
    assert turned_to_rest(turned) == (turned, 0.0)


def test_a_tube_on_its_side_rolls_and_is_stood_up_but_the_screw_on_its_end_stands():
    tube = trimesh.creation.annulus(r_min=0.012, r_max=0.015, height=0.04, sections=48)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.radians(90), [1, 0, 0]))
    mesh = prepare(tube, name="tube", remesh=None)
    mesh.units = "m"
    turned, angle = turned_to_rest(mesh)
    assert angle == pytest.approx(90.0, abs=0.5)  # it lay on a facet 3.75 degrees from rolling
    extent = turned.vertices.max(0).values - turned.vertices.min(0).values
    assert (extent / extent.max()).tolist() == pytest.approx([0.75, 0.75, 1.0], abs=1e-3)  # on its end
    screw = load_object("hex_screw")  # on its thread end, 8.5 degrees from tipping: it stands
    assert np.allclose(resting_turn(screw), np.eye(3))


def test_the_real_anchor_is_turned_to_rest_on_the_table_before_its_demo(shared_meshes):
    """As given, the CGAL anchor stands on the end of its flange and falls 20 degrees onto its plate's
    edge when put down (MuJoCo agrees), so its demo grasped where the part no longer was."""
    mesh, note = _load(Source("bracket_anchor", str(shared_meshes / "bracket_anchor.off"), "bracket"))
    assert "turned 20 degrees into the pose it rests in" in note
    assert np.allclose(resting_turn(mesh), np.eye(3))
    joint, note = _load(Source("bracket_joint", str(shared_meshes / "bracket_joint.off"), "bracket"))
    assert "turned" not in (note or "")  # it stands as given
