"""Trajectory transfer: identity, known deformations, the pre-simulation checks, IK and gradients."""

import dataclasses

import numpy as np
import pytest
import torch
from conftest import scaled

from slipdiff import se3
from slipdiff.correspondence import face_normals
from slipdiff.demo import object_points
from slipdiff.errors import SlipdiffError
from slipdiff.grasp import TABLE_CLEARANCE, lowest_hand_point, opening_for
from slipdiff.robot import PAD_HALF_LENGTH
from slipdiff.transfer import check_collisions, solve_joints, stage1, transfer


def test_identity_variant_reproduces_the_source(nut_demo):
    mesh, demo = nut_demo
    out = transfer(demo, mesh, *scaled(mesh, 1, 1, 1))
    after_approach = np.flatnonzero(demo.phase > 0)
    tcp = out.tcp_poses[0].numpy()
    assert np.abs(tcp[after_approach] - demo.tcp_poses[after_approach]).max() < 1e-9
    assert np.abs(out.object_poses[0].numpy() - demo.object_poses).max() < 1e-9
    assert np.abs(tcp[0] - demo.tcp_poses[0]).max() < 1e-12  # starts where the robot stands
    assert not out.replaced.any() and not out.curvature_change.any() and out.grasp_changes == ["kept"]


def test_wider_variant_widens_the_grasp_and_sits_on_the_table(nut_demo):
    mesh, demo = nut_demo
    vertices, frames = scaled(mesh, 1.2, 1.2, 0.8)
    out = transfer(demo, mesh, vertices, frames)
    assert abs(out.width.item() - 1.2 * demo.width) < 1e-6
    # Stage 1: the variant's lowest point is where the canonical's was, at the start and at the goal
    points = torch.as_tensor(object_points(mesh, vertices[0]))
    canonical = torch.as_tensor(object_points(mesh))
    for pose, source in ((out.start[0], demo.object_poses[0]), (out.goal[0], demo.object_poses[-1])):
        resting = se3.apply(torch.as_tensor(source), canonical)[:, 2].min()
        assert abs(se3.apply(pose, points)[:, 2].min() - resting) < 1e-5
    # the fingers open for the new width and squeeze the same (after release also by what the nut slid while held)
    wider = (out.fingers[0] - torch.as_tensor(demo.targets[1])).numpy() - 0.1 * demo.width
    assert np.abs(wider[:demo.phases.lowered + 1]).max() < 1e-7 and 0 <= wider[demo.phases.lowered + 1:].min() < 1e-4
    assert out.grasp_changes == ["adjusted"]
    # the grasp is mapped, not replaced, and the joints follow
    path = solve_joints(demo, out)
    assert bool(path.ok.all())
    assert not check_collisions(demo, mesh, vertices, out).any()


def test_taller_variant_is_flagged_as_a_hand_collision(nut_demo):
    mesh, demo = nut_demo
    # Stretch the nut upwards above its contacts only: the grasp stays, the palm meets the top.
    points = object_points(mesh)
    grip = demo.contact_points[:, 2].max()
    points[:, 2] = np.where(points[:, 2] > grip, grip + 15 * (points[:, 2] - grip), points[:, 2])
    unit = (torch.as_tensor(points) / demo.metres_per_unit - mesh.offset) / mesh.scale
    vertices, frames = unit[None], torch.eye(3, dtype=unit.dtype).expand(1, len(unit), 3, 3)
    out = transfer(demo, mesh, vertices, frames, adjust=False)
    out.collision = check_collisions(demo, mesh, vertices, out)
    assert out.collision[0, demo.phases.closed]
    out.joints = solve_joints(demo, out)
    assert out.causes() == ["collision"]


def test_stage1_keeps_the_offsets_from_the_geodesic(nut_demo):
    _, demo = nut_demo
    shift = torch.tensor([0.0, 0.01], dtype=torch.float64)
    path, start, goal = stage1(demo, shift)
    source = torch.as_tensor(demo.object_poses)
    assert torch.allclose(path[0], source, atol=1e-12)
    # a pure vertical shift of start and goal moves every pose by it
    assert torch.allclose(path[1, :, 2, 3] - source[:, 2, 3], torch.full((demo.steps,), 0.01, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(path[1, :, :3, :3], source[:, :3, :3], atol=1e-9)


def test_transfer_is_differentiable_in_the_vertices(nut_demo):
    mesh, demo = nut_demo

    def grasp_position(s):
        v = mesh.vertices
        centre = (v.min(0).values + v.max(0).values) / 2
        vertices = (centre + (v - centre) * torch.stack([s, s, torch.ones_like(s)]))[None]
        frames = torch.eye(3, dtype=v.dtype).expand(1, v.shape[0], 3, 3)
        out = transfer(demo, mesh, vertices, frames, adjust=False)
        return torch.cat([out.tcp_poses[0, demo.phases.closed, :3, 3], out.width])

    s = torch.tensor(1.1, dtype=torch.float64, requires_grad=True)
    (jac,) = torch.autograd.functional.jacobian(grasp_position, (s,))
    h = 1e-6
    fd = (grasp_position(s.detach() + h) - grasp_position(s.detach() - h)) / (2 * h)
    assert torch.allclose(jac, fd, atol=1e-6)
    assert jac[3].abs() > 0.01  # the width grows with the scale


def test_a_grasp_too_low_for_the_table_is_raised_keeping_the_mapped_contacts(nut_demo):
    mesh, demo = nut_demo
    # The premise, whatever grasp the recording chose: a demo whose fingertips reach 1 mm above the
    # table, below its contacts (the hand and every TCP pose moved along the approach).
    opening = opening_for(demo.width)
    clearance = lowest_hand_point(demo.grasp, opening) - object_points(mesh)[:, 2].min()
    step = np.eye(4)
    step[2, 3] = (clearance - 0.001) / -demo.grasp[2, 2]
    demo = dataclasses.replace(demo, grasp=demo.grasp @ step, tcp_poses=demo.tcp_poses @ step)
    vertices, frames = scaled(mesh, 1, 1, 0.6)  # a flat nut: the mapped grasp puts the fingertips into the table
    mapped = transfer(demo, mesh, vertices, frames, adjust=False)
    out = transfer(demo, mesh, vertices, frames)
    assert bool(out.raised[0]) and not bool(out.replaced[0]) and out.grasp_changes == ["raised"]
    assert torch.equal(out.contacts, mapped.contacts)
    table = float(torch.as_tensor(object_points(mesh, vertices[0]))[:, 2].min())
    opening = opening_for(float(out.width[0]))
    assert lowest_hand_point(mapped.grasp[0].numpy(), opening) < table + 0.001
    assert lowest_hand_point(out.grasp[0].numpy(), opening) >= table + TABLE_CLEARANCE - 1e-9
    # moved straight back along the approach: the pads' plane and the closing axis are unchanged
    step = out.grasp[0, :3, 3] - mapped.grasp[0, :3, 3]
    assert torch.allclose(out.grasp[0, :3, :3], mapped.grasp[0, :3, :3])
    assert torch.linalg.cross(step, mapped.grasp[0, :3, 2], dim=0).norm() < 1e-12 and step @ mapped.grasp[0, :3, 2] < 0


def test_the_closing_axis_keeps_its_angles_to_the_contact_normals(nut_demo):
    mesh, demo = nut_demo
    v = mesh.vertices
    shear = v.clone()
    shear[:, 0] += 0.3 * (v[:, 1] - v[:, 1].mean())  # turns the flats' normals, not only their positions
    frames = torch.eye(3, dtype=v.dtype).expand(1, v.shape[0], 3, 3)
    out = transfer(demo, mesh, shear[None], frames, adjust=False)
    faces = torch.as_tensor(demo.contact_faces)

    def cones(points, y):
        n = face_normals(points, mesh.faces, faces)[0]
        return torch.stack([torch.arccos(n[0] @ y), torch.arccos(-n[1] @ y)])

    before = cones(torch.as_tensor(object_points(mesh))[None], torch.as_tensor(demo.grasp[:3, 1]))
    after = cones(torch.as_tensor(object_points(mesh, shear))[None], out.grasp[0, :3, 1])
    assert torch.allclose(after.sum(), before.sum(), atol=1e-3)  # both within the cones as in the source
    assert after.max() < np.radians(5)


def test_the_papers_stage2_keeps_the_hand_on_the_object_and_the_finger_commands(nut_demo):
    mesh, demo = nut_demo
    vertices, frames = scaled(mesh, 1.2, 1.2, 0.8)
    ours, paper = (transfer(demo, mesh, vertices, frames, stage2=k) for k in ("slipdiff", "paper"))
    G = torch.as_tensor(demo.grasp)
    assert torch.allclose(paper.grasp[0], G) and not torch.allclose(ours.grasp[0], G, atol=1e-4)
    in_object = se3.inverse(paper.object_poses[0]) @ paper.tcp_poses[0]
    source = np.linalg.inv(demo.object_poses) @ demo.tcp_poses
    after_approach = np.flatnonzero(demo.phase > 0)
    assert np.abs(in_object.numpy()[after_approach] - source[after_approach]).max() < 1e-9  # g'_i = T'_i T_i^-1 g_i
    assert torch.equal(paper.fingers[0], torch.as_tensor(demo.targets[1]))
    assert paper.grasp_changes == ["kept"] and ours.grasp_changes == ["adjusted"]
    assert torch.allclose(paper.contacts, ours.contacts)  # both judged on the mapped contacts
    with pytest.raises(SlipdiffError, match="unknown Stage 2"):
        transfer(demo, mesh, vertices, frames, stage2="mine")


def test_the_demo_grasp_of_a_large_real_part_is_kept_on_its_own_shape():
    """A 10 cm stand: its pads were checked on the grasp search's dense samples, and transfer checks
    them as densely (on the sparser collision samples a pad found no surface under it, and every
    variant's grasp was replaced)."""
    from slipdiff.demo import cached_demo
    from slipdiff.pipeline import _load
    from slipdiff.realmeshes import real_sources

    mesh, _ = _load(next(s for s in real_sources(None) if s.name == "bracket_stand"))
    demo = cached_demo(mesh)
    out = transfer(demo, mesh, *scaled(mesh, 1, 1, 1))
    assert out.grasp_changes == ["kept"] and not out.replaced.any()


def test_fingertips_that_would_land_on_a_wider_part_below_the_contacts_are_raised_keeping_them():
    """The spider gear widens below its grasp; 30 % flatter, the mapped grasp's fingertips would come
    down on the teeth under the contacts, well above the table. Moved back along the approach until
    they clear, the mapped contacts still on the pads, it collides nowhere on the way."""
    from slipdiff.demo import cached_demo
    from slipdiff.pipeline import _load
    from slipdiff.realmeshes import real_sources

    mesh, _ = _load(next(s for s in real_sources(None) if s.name == "gear_spider_gear"))
    demo = cached_demo(mesh)
    vertices, frames = scaled(mesh, 1, 1, 0.7)
    mapped = transfer(demo, mesh, vertices, frames, adjust=False)
    assert check_collisions(demo, mesh, vertices, mapped).any()  # the premise
    out = transfer(demo, mesh, vertices, frames)
    assert out.grasp_changes == ["raised"] and torch.equal(out.contacts, mapped.contacts)
    assert not check_collisions(demo, mesh, vertices, out).any()
    back = (mapped.grasp[0, :3, 3] - out.grasp[0, :3, 3]).numpy()
    assert np.allclose(out.grasp[0, :3, :3], mapped.grasp[0, :3, :3])
    assert back @ out.grasp[0, :3, 2].numpy() == pytest.approx(np.linalg.norm(back))  # straight back along the approach
    assert 0.0 < np.linalg.norm(back) <= PAD_HALF_LENGTH


def test_the_hand_opens_wider_by_what_the_object_slid_in_it_before_it_lets_go(nut_demo):
    """The path up after release is the source's relative to where the object came to lie: had it slid
    3 mm along the closing axis while held, one pad would leave 3 mm nearer its wall."""
    mesh, demo = nut_demo
    closed, lowered = demo.phases.closed, demo.phases.lowered
    slid = demo.object_poses.copy()  # along the hand's closing axis, 3 mm by the time it is put down
    share = np.clip((np.arange(len(slid)) - closed) / (lowered - closed), 0, 1)
    slid[:, :3, 3] += 0.003 * share[:, None] * demo.tcp_poses[:, :3, 1]
    out = transfer(dataclasses.replace(demo, object_poses=slid), mesh, *scaled(mesh, 1, 1, 1))
    still = transfer(demo, mesh, *scaled(mesh, 1, 1, 1))
    widened = (out.fingers - still.fingers)[0].numpy()
    assert np.abs(widened[:lowered + 1]).max() < 1e-12
    assert widened[lowered + 1:] == pytest.approx(0.003, abs=1e-4)


def test_turn_onto_is_the_shortest_turn_and_half_a_turn_for_opposite_directions():
    """se3.turn_onto (a file's up axis onto +z, a resting face onto the table): a proper rotation taking
    a onto b by the angle between them, about an axis across both; opposite directions get half a
    turn about the axis across a nearest to x."""
    rng = np.random.default_rng(3)
    for a, b in rng.normal(size=(20, 2, 3)):
        a, b = (torch.as_tensor(v / np.linalg.norm(v)) for v in (a, b))
        turn = se3.turn_onto(a, b)
        assert torch.allclose(turn @ a, b, atol=1e-12) and float(torch.det(turn)) == pytest.approx(1.0)
        angle = torch.arccos(((torch.trace(turn) - 1) / 2).clamp(-1, 1))
        assert float(angle) == pytest.approx(float(torch.arccos((a @ b).clamp(-1, 1))), abs=1e-7)
    z, x = torch.eye(3, dtype=torch.float64)[2], torch.eye(3, dtype=torch.float64)[0]
    assert torch.allclose(se3.turn_onto(-z, z), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)), atol=1e-12)
    assert torch.allclose(se3.turn_onto(x, -x), torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64)), atol=1e-12)
    assert torch.equal(se3.turn_onto(z, z), torch.eye(3, dtype=torch.float64))
