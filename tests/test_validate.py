"""MuJoCo validation of transferred demos: a good transfer passes, broken ones fail with their cause;
a variant's collision parts are the canonical ones carried through the correspondence."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from conftest import scaled
from slipdiff import load_builtin, se3
from slipdiff.demo import object_points
from slipdiff.sim import convex_parts, embed_parts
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
    verdict, _ = validate_variant(demo, embed_parts(convex_parts(canonical, faces), canonical, faces),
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


def _bracket_parts():
    mesh = load_builtin("l_bracket")
    canonical, faces = object_points(mesh), mesh.faces.numpy()
    parts = convex_parts(canonical, faces)
    return mesh, canonical, parts, embed_parts(parts, canonical, faces)


def test_parts_carried_onto_the_canonical_shape_are_its_own_parts():
    _, canonical, parts, embedding = _bracket_parts()
    carried = embedding.carry(canonical)
    assert [len(v) for v, _ in carried] == [len(v) for v, _ in parts]
    assert all((f == f0).all() for (_, f), (_, f0) in zip(carried, parts))
    assert max(np.abs(v - v0).max() for (v, _), (v0, _) in zip(carried, parts)) < 1e-4  # m


def test_parts_follow_a_rigid_motion_and_a_stretch_of_the_shape():
    mesh, canonical, _, embedding = _bracket_parts()
    rotation = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix()
    shift = np.array([0.1, -0.2, 0.05])
    moved = embedding.carry(canonical @ rotation.T + shift)
    for (v, _), (v0, _) in zip(moved, embedding.carry(canonical)):
        np.testing.assert_allclose(v, v0 @ rotation.T + shift, atol=1e-12)
    stretch = np.array([1.3, 1.0, 1.0])  # 30 % longer along x about the centre
    centre = canonical.mean(0)
    carried = np.concatenate([v for v, _ in embedding.carry((canonical - centre) * stretch + centre)])
    original = np.concatenate([v for v, _ in embedding.carry(canonical)])
    extent = np.ptp(carried, 0) / np.ptp(original, 0)
    np.testing.assert_allclose(extent, stretch, atol=0.02)


def test_a_rollout_records_each_pads_contacts_with_the_object(nut_demo):
    """What a rollout records per finger is MuJoCo's contacts between that pad and the object: their
    mean point, and their summed normal turned to point into the finger (read here from the contact
    arrays one by one); nothing before the hand reaches the nut."""
    from slipdiff.sim import ObjectModel, build_scene
    from slipdiff.sim.replay import _finger_contacts, _geom_roles, replay

    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    scene = build_scene(ObjectModel(convex_parts(points, faces)), demo.start_pose)
    q, fingers = demo.targets
    held = demo.phases.lifted + 1
    rollout = replay(scene, q[:held], fingers[:held], fps=demo.fps)  # the scene is left at the lifted frame
    assert not rollout.touching[0].any() and np.isnan(rollout.contact_points[0]).all()
    touching, at, normal = _finger_contacts(scene, _geom_roles(scene))
    assert np.array_equal(touching, rollout.touching[-1]) and np.array_equal(at, rollout.contact_points[-1])
    contacts, ncon = scene.data.contact, scene.data.ncon
    for k, pad in enumerate(scene.finger_geoms):
        sides = [(i, 1.0 if contacts.geom2[i] in pad else -1.0) for i in range(ncon)
                 if {int(contacts.geom1[i]), int(contacts.geom2[i])} & pad
                 and {int(contacts.geom1[i]), int(contacts.geom2[i])} & scene.object_geoms]
        assert touching[k] and sides
        np.testing.assert_allclose(at[k], np.mean([contacts.pos[i] for i, _ in sides], axis=0), atol=1e-12)
        summed = np.sum([s * contacts.frame[i, :3] for i, s in sides], axis=0)
        np.testing.assert_allclose(normal[k], summed / np.linalg.norm(summed), atol=1e-12)
