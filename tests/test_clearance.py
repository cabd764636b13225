"""Whole-robot collision checks of a planned path (MuJoCo's collision detection), before simulation."""

import numpy as np
import pytest
import torch

from slipdiff import se3
from slipdiff.demo import object_points
from slipdiff.sim import ObjectModel, build_scene, convex_parts
from slipdiff.sim.clearance import robot_collision
from slipdiff.sim.validate import Job, gripping_frames, run_job

ELBOW_DOWN = np.array([0.0, 1.6, 0.0, -1.0, 0.0, -0.5, 0.785])  # the arm bent down: link 5 in the table


@pytest.fixture(scope="module")
def nut_scene(nut_demo):
    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    parts = convex_parts(points, faces)
    return mesh, demo, parts, build_scene(ObjectModel(parts), demo.start_pose)


def test_the_source_path_is_clear(nut_scene):
    _, demo, _, scene = nut_scene
    q, fingers = demo.targets
    assert robot_collision(scene, q, fingers, demo.object_poses, gripping_frames(demo.phase)) is None


def test_an_arm_link_in_the_table_is_named(nut_scene):
    _, demo, _, scene = nut_scene
    q, fingers = demo.targets
    q = q.copy()
    q[200] = ELBOW_DOWN  # one frame of the carry
    hit = robot_collision(scene, q, fingers, demo.object_poses, gripping_frames(demo.phase))
    assert (hit.frame, hit.link, hit.other) == (200, "panda_link5", "table") and hit.depth > 0.01


def test_the_check_leaves_the_scene_touching_as_it_did(nut_scene):
    """While it runs the object and the table do not touch each other; after it, even one that found a
    collision, they do again (the rollout that follows needs the nut on the table)."""
    _, demo, _, scene = nut_scene
    q, fingers = demo.targets
    before = scene.model.geom_contype.copy()
    q = q.copy()
    q[200] = ELBOW_DOWN
    assert robot_collision(scene, q, fingers, demo.object_poses, gripping_frames(demo.phase)) is not None
    np.testing.assert_array_equal(scene.model.geom_contype, before)
    assert before[scene.model.geom("table").id] and all(before[g] for g in scene.object_geoms)


def test_the_palm_in_the_object_collides_while_the_gripping_fingers_do_not(nut_scene):
    _, demo, _, scene = nut_scene
    q, fingers = demo.targets
    held = gripping_frames(demo.phase)
    closed = demo.phases.closed
    # the fingers close to inside the nut by design while they grip it: that is the grasp
    assert robot_collision(scene, q, fingers, demo.object_poses, held) is None
    everywhere = np.ones_like(held)
    assert robot_collision(scene, q[closed:closed + 1], fingers[closed:closed + 1], demo.object_poses[closed:closed + 1],
                           ~everywhere[:1]).link in ("panda_leftfinger", "panda_rightfinger")
    # the nut pushed 5 cm up into the hand: the palm meets it
    up = se3.translation(torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64))
    raised = demo.object_poses.copy()
    raised[held] = up.numpy() @ raised[held]
    hit = robot_collision(scene, q, fingers, raised, held)
    assert hit.link == "panda_hand" and hit.other == "object"


def test_a_colliding_path_is_not_simulated_and_its_cause_names_the_link(nut_scene):
    mesh, demo, parts, _ = nut_scene
    q, fingers = demo.targets
    q = q.copy()
    q[150] = ELBOW_DOWN
    points = object_points(mesh)
    job = Job(demo.fps, demo.phase, demo.phases, parts, demo.start_pose, demo.goal_pose, demo.contact_points, q, fingers,
              (points.min(0) + points.max(0)) / 2, demo.object_poses)
    verdict, rollout = run_job(job)
    assert rollout is None and verdict.cause == "collision"
    assert verdict.figures["collision_link"] == "panda_link5" and verdict.figures["collision_with"] == "table"
