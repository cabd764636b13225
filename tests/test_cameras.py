"""The cameras frame the object: the front camera sees it wherever it goes, the wrist camera large."""

import mujoco
import numpy as np
import pytest

from slipdiff.demo import object_points
from slipdiff.sim import ObjectModel, build_scene, convex_parts
from slipdiff.sim.replay import replay
from slipdiff.sim.scene import CAMERAS, FAR_CAMERAS


@pytest.fixture(scope="module")
def views(nut_demo):
    """Per camera, at four moments (before the grasp, held, carried, placed): the object's share of the
    pixels and its width in pixels, from MuJoCo's segmentation rendering (128 x 128)."""
    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    scene = build_scene(ObjectModel(convex_parts(points, faces)), demo.start_pose, image_size=128)
    q, fingers = demo.targets
    p = demo.phases
    moments = [p.closed - 30, p.closed, (p.lifted + p.lowered) // 2, p.end]
    renderer = mujoco.Renderer(scene.model, 128, 128)
    renderer.enable_segmentation_rendering()
    out = {c: [] for c in ("front", "wrist")}
    rollout = replay(scene, q[:p.end + 1], fingers[:p.end + 1], fps=demo.fps)
    for t in moments:
        d = scene.data
        d.qpos[scene.arm_qpos], d.qpos[scene.finger_qpos] = rollout.qpos[t, :7], rollout.qpos[t, 7:]
        a, T = scene.object_qpos, rollout.object_poses[t]
        d.qpos[a:a + 3] = T[:3, 3]
        mujoco.mju_mat2Quat(d.qpos[a + 3:a + 7], T[:3, :3].ravel().copy())
        mujoco.mj_forward(scene.model, d)
        for camera in out:
            renderer.update_scene(d, camera=camera)
            mask = np.isin(renderer.render()[..., 0], list(scene.object_geoms))
            cols = np.flatnonzero(mask.any(0))
            out[camera].append((mask.mean(), int(np.ptp(cols)) + 1 if cols.size else 0))
    renderer.close()
    return out


def test_the_front_camera_sees_the_object_at_every_moment(views):
    shares = [s for s, _ in views["front"]]
    assert min(shares) > 0.001  # a 24 mm nut, 0.75 m away, in every moment (a mug: 2.5-3 %)
    assert min(w for _, w in views["front"]) >= 5


def test_the_wrist_camera_sees_the_held_object_large(views):
    held = views["wrist"][1:3]
    assert min(s for s, _ in held) > 0.04 and min(w for _, w in held) >= 30  # a mug: 36-41 %


def test_the_cameras_draw_the_objects_surface_and_the_physics_keeps_its_parts(nut_demo):
    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    parts = convex_parts(points, faces)
    plain = build_scene(ObjectModel(parts), demo.start_pose, image_size=128)
    seen = build_scene(ObjectModel(parts, surface=(points, faces)), demo.start_pose, image_size=128)
    surface = seen.model.geom("object_surface").id
    assert seen.model.body_mass[seen.object_body] == plain.model.body_mass[plain.object_body]  # massless surface
    assert (seen.model.geom_contype[surface], seen.model.geom_conaffinity[surface]) == (0, 0)
    drawn, shares = {}, {}
    for name, scene in (("parts", plain), ("surface", seen)):
        mujoco.mj_forward(scene.model, scene.data)
        renderer = mujoco.Renderer(scene.model, 128, 128)
        renderer.enable_segmentation_rendering()
        renderer.update_scene(scene.data, camera="front")
        ids = renderer.render()[..., 0]
        renderer.close()
        drawn[name] = set(np.unique(ids).tolist()) & scene.object_geoms
        shares[name] = np.isin(ids, list(scene.object_geoms)).mean()
    assert len(drawn["parts"]) > 1 and drawn["surface"] == {surface}  # no convex part drawn beside the surface
    assert shares["surface"] == pytest.approx(shares["parts"], rel=0.2)  # the parts' hulls cover the same nut


def test_leaving_out_the_geoms_outside_each_view_changes_no_pixel_of_an_episode(nut_demo, monkeypatch):
    """Every frame of the nut's demo, both cameras at 128 pixels, is the same with the culling as with
    every geom drawn, and the culling leaves out most of the arm in the wrist camera's frames (what it
    is for) and some in the front camera's frames."""
    from slipdiff.sim import culling

    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    parts = convex_parts(points, faces)
    q, fingers = demo.targets
    left_out = {"front": [], "wrist": []}
    outside = culling.FrustumCulling.outside

    def counted(self, data, camera):
        hidden = outside(self, data, camera)
        left_out[camera].append(len(hidden))
        return hidden

    def rollout():  # a scene of its own: a rollout leaves the object where it put it
        scene = build_scene(ObjectModel(parts, surface=(points, faces)), demo.start_pose, image_size=128)
        renderer = mujoco.Renderer(scene.model, 128, 128)
        groups = scene.model.geom_group.copy()
        out = replay(scene, q, fingers, fps=demo.fps, renderer=renderer, cameras=("front", "wrist"))
        renderer.close()
        assert np.array_equal(scene.model.geom_group, groups)  # every geom back in its own group
        return out

    monkeypatch.setattr(culling.FrustumCulling, "outside", counted)
    culled = rollout()
    monkeypatch.setattr(culling.FrustumCulling, "outside", lambda self, data, camera: np.zeros(0, np.int64))
    drawn = rollout()
    assert np.mean(left_out["wrist"]) >= 5 and max(left_out["front"]) >= 1, {c: np.mean(n) for c, n in left_out.items()}
    assert len(left_out["wrist"]) == len(q)
    for camera in ("front", "wrist"):
        assert np.array_equal(culled.images[camera], drawn.images[camera]), camera


def test_a_far_camera_draws_the_objects_far_surface_and_the_others_its_surface(nut_demo):
    """With a far surface in the scene, the front camera (a far one, `scene.FAR_CAMERAS`) draws it in
    place of the surface, the wrist camera and a plain render draw the surface, every geom goes back to
    its group, and the front frame differs from the surface's in few pixels."""
    from slipdiff.mesh import fewer_faces
    from slipdiff.sim.culling import FrustumCulling

    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    kept, far = np.unique(fewer_faces(points, faces, 1000), return_inverse=True)
    scene = build_scene(ObjectModel(convex_parts(points, faces), surface=(points, faces),
                                    far_surface=(points[kept], far.reshape(-1, 3))), demo.start_pose, image_size=128)
    m, d = scene.model, scene.data
    q, fingers = demo.targets
    d.qpos[scene.arm_qpos], d.qpos[scene.finger_qpos] = q[demo.phases.closed], fingers[demo.phases.closed]
    mujoco.mj_forward(m, d)
    surface, far_surface = m.geom("object_surface").id, m.geom("object_surface_far").id
    renderer, culling, groups = mujoco.Renderer(m, 128, 128), FrustumCulling(m, CAMERAS, 128, 128), m.geom_group.copy()

    def render(camera, culled=True, segmentation=False):
        renderer.enable_segmentation_rendering() if segmentation else renderer.disable_segmentation_rendering()
        culling.update_scene(renderer, d, camera) if culled else renderer.update_scene(d, camera=camera)
        return renderer.render().copy()

    drawn = lambda *args: set(np.unique(render(*args, segmentation=True)[..., 0]).tolist()) & {surface, far_surface}  # noqa: E731
    assert FAR_CAMERAS == ("front",)
    assert drawn("front") == {far_surface} and drawn("wrist") == {surface} and drawn("front", False) == {surface}
    assert np.array_equal(m.geom_group, groups)
    apart = np.abs(render("front").astype(int) - render("front", False)).max(-1) > 8
    assert 0 < apart.mean() < 0.01, apart.mean()  # the nut's surface at a third of its triangles, 0.75 m away
    renderer.close()


def test_the_cameras_draw_the_robot_through_lighter_twins_that_leave_the_physics_alone(nut_demo, monkeypatch):
    """Each robot link is drawn through a twin of its collision mesh with about half the triangles, in
    the same place (the robot's pixels in both cameras' frames are nearly those of the collision meshes
    drawn), massless and touching nothing: a rollout is the same, bit for bit, without the twins."""
    from slipdiff.sim import scene as scene_module
    from slipdiff.sim.scene import COLLISION_GROUP, ROBOT_CAMERA_SHARE

    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    parts = convex_parts(points, faces)
    q, fingers = demo.targets

    def rollout():
        scene = build_scene(ObjectModel(parts), demo.start_pose, image_size=128)
        return scene, replay(scene, q, fingers, fps=demo.fps)

    def robot_pixels(scene, rollout, t, camera):
        m, d = scene.model, scene.data
        d.qpos[scene.arm_qpos], d.qpos[scene.finger_qpos] = rollout.qpos[t, :7], rollout.qpos[t, 7:]
        mujoco.mj_forward(m, d)
        renderer = mujoco.Renderer(m, 128, 128)
        renderer.enable_segmentation_rendering()
        renderer.update_scene(d, camera=camera)
        ids = renderer.render()[..., 0]
        renderer.close()
        robot = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("panda")]
        return np.isin(ids, robot)

    twinned, with_twins = rollout()
    monkeypatch.setattr(scene_module, "_camera_twins", lambda spec: None)
    plain, without = rollout()
    assert np.array_equal(with_twins.qpos, without.qpos) and np.array_equal(with_twins.object_poses, without.object_poses)
    m = twinned.model
    assert np.array_equal(m.body_mass, plain.model.body_mass)
    robot = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("panda")]
    collision = [g for g in robot if m.geom_group[g] == COLLISION_GROUP]
    twins = [g for g in robot if m.geom_group[g] == 0]
    assert len(collision) == len(twins) == sum(plain.model.body(plain.model.geom_bodyid[g]).name.startswith("panda")
                                               for g in range(plain.model.ngeom))
    assert not m.geom_contype[twins].any() and not m.geom_conaffinity[twins].any()
    assert [m.geom_bodyid[g] for g in collision] == [m.geom_bodyid[g] for g in twins]
    drawn = m.mesh_facenum[m.geom_dataid[twins]].sum()
    assert drawn <= 1.05 * ROBOT_CAMERA_SHARE * m.mesh_facenum[m.geom_dataid[collision]].sum(), drawn
    p = demo.phases
    for t in (0, p.closed, (p.lifted + p.lowered) // 2):
        for camera in CAMERAS:
            a, b = robot_pixels(twinned, with_twins, t, camera), robot_pixels(plain, without, t, camera)
            assert (a & b).sum() >= 0.95 * (a | b).sum() > 0, (t, camera, (a & b).sum() / (a | b).sum())


def test_the_cameras_see_no_site_of_the_robot(nut_demo):
    """The TCP site is a frame for the kinematics: no camera frame shows it, in the main job's
    rendering (`culling`) or in MuJoCo's default one, even where it is in view (the wrist camera looks
    between the fingers, where it sits)."""
    from slipdiff.sim.culling import FrustumCulling

    mesh, demo = nut_demo
    points, faces = object_points(mesh), mesh.faces.numpy()
    scene = build_scene(ObjectModel(convex_parts(points, faces)), demo.start_pose, image_size=128)
    m, d = scene.model, scene.data
    q, fingers = demo.targets
    t = demo.phases.closed - 30  # above the nut, the fingers open
    d.qpos[scene.arm_qpos], d.qpos[scene.finger_qpos] = q[t], fingers[t]
    mujoco.mj_forward(m, d)
    renderer, culling = mujoco.Renderer(m, 128, 128), FrustumCulling(m, CAMERAS, 128, 128)
    renderer.enable_segmentation_rendering()
    for camera in CAMERAS:
        for update in (lambda: culling.update_scene(renderer, d, camera), lambda: renderer.update_scene(d, camera=camera)):
            update()
            assert mujoco.mjtObj.mjOBJ_SITE not in renderer.render()[..., 1], camera
    m.site_group[scene.tcp_site] = 0  # where it was drawn: the wrist camera sees it
    renderer.update_scene(d, camera="wrist")
    assert (renderer.render()[..., 1] == mujoco.mjtObj.mjOBJ_SITE).sum() > 10
    renderer.close()
