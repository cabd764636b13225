"""MuJoCo validation of transferred demos: a good transfer passes, broken ones fail with their cause."""

import torch

from conftest import scaled
from slipdiff import se3
from slipdiff.demo import object_points
from slipdiff.sim import convex_parts
from slipdiff.sim.validate import validate_variant
from slipdiff.transfer import check_collisions, solve_joints, transfer


def _transferred(mesh, demo, vertices, frames):
    out = transfer(demo, mesh, vertices, frames)
    out.collision = check_collisions(demo, mesh, vertices, out)
    solve_joints(demo, out)
    return out


def _simulate(mesh, demo, out, vertices):
    canonical = object_points(mesh)
    faces = mesh.faces.numpy()
    verdict, _ = validate_variant(demo, canonical, faces, convex_parts(canonical, faces),
                                  object_points(mesh, vertices[0]), out, 0)
    return verdict


def test_widened_nut_is_picked_and_placed(nut_demo):
    mesh, demo = nut_demo
    vertices, frames = scaled(mesh, 1.15, 1.15, 1.0)
    verdict = _simulate(mesh, demo, _transferred(mesh, demo, vertices, frames), vertices)
    assert verdict.success, verdict
    assert verdict.figures["placement_error_m"] < 0.02 and verdict.figures["lift_m"] > 0.19


def test_grasp_moved_three_centimetres_off_the_contacts_fails(nut_demo):
    mesh, demo = nut_demo
    vertices, frames = scaled(mesh, 1.0, 1.0, 1.0)
    out = _transferred(mesh, demo, vertices, frames)
    off = se3.translation(torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64))
    out.tcp_poses = out.tcp_poses @ off  # 3 cm along the hand's x axis, beside the nut
    solve_joints(demo, out)
    verdict = _simulate(mesh, demo, out, vertices)
    assert not verdict.success and verdict.cause == "no_force_closure"


def test_the_wrong_variants_trajectory_fails(nut_demo):
    mesh, demo = nut_demo
    tall, frames = scaled(mesh, 1.0, 1.0, 4.0)
    out = _transferred(mesh, demo, tall, frames)  # the grasp of a nut 4 times as tall
    out.start, out.goal = torch.as_tensor(demo.start_pose[None]), torch.as_tensor(demo.goal_pose[None])
    canonical, _ = scaled(mesh, 1.0, 1.0, 1.0)
    verdict = _simulate(mesh, demo, out, canonical)  # ... replayed on the real nut
    assert not verdict.success and verdict.cause == "no_force_closure"
