"""The MuJoCo scene, built in code with `mujoco.MjSpec`: table, Panda, one free object of convex parts.

Stated physical parameters: object density 1000 kg/m^3 (a plastic part), friction 1.0 between the
fingers and the object (`finger_friction`), 0.8 between the object and the table, torsional friction
0.01 so a pinch resists spinning. MuJoCo takes the larger friction of a contact's two geoms unless one
has the higher `priority`; the robot's geoms have the highest and the table the next, so each of
these numbers is what runs (and the judge's friction cones use the same finger friction).
The table top is the plane z = 0 of the robot's base frame. What touches it is a MuJoCo plane there
(`table`); the cameras see a 2 cm thick board under it (`table_board`, touching nothing). A plane's
contacts with a convex part are MuJoCo's cheapest (its vertices below the plane), where a box's go
through the general convex-convex search: the rollouts' physics took about a quarter less CPU time,
and the objects ended where they did on the box to within 0.6 mm (a scratch measurement).

Cameras: `front` looks at the workspace from in front of the robot, framed on the table between the
start and the goal and the height of the lift; `wrist` rides on the hand and looks along the
approach between the fingers, as a wrist camera on a Franka hand does. They draw the robot through
lighter twins of its collision meshes (ROBOT_CAMERA_SHARE), which touch nothing: the physics is the same.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..defaults import CAMERAS
from ..robot import ARM_JOINTS, FINGER_JOINTS, HAND_LINK, panda_spec

DENSITY = 1000.0  # kg/m^3
FRICTION = 1.0
TABLE_FRICTION = 0.8
TORSIONAL_FRICTION = 0.01
TIMESTEP = 0.002  # s
# Stiffer contacts than MuJoCo's default (time constant 0.02 s): a pinched part sits in the pads
# about 0.5 mm deep instead of 3 mm and cannot pivot on the soft contact.
CONTACT_SOLREF = [0.005, 1.0]
# Geom groups: a camera draws groups 0-2 (MuJoCo's default); an object's convex parts go in COLLISION_GROUP
# when it has a surface to be seen, which is drawn instead (massless, touching nothing): the cameras then
# see the mug's rim and bore, not the hulls that stand in for them in the physics
OBJECT_COLOUR = [0.2, 0.5, 0.8, 1]
COLLISION_GROUP = 3
# Triangles of the object's surface the cameras draw (`mesh.fewer_faces`): at 128 pixels the wrist
# camera's close view of a mug's rim shows no more, and Mesa's software renderer pays per triangle.
# The far cameras (the front one, 0.75 m away: a mug there is about 20 pixels wide) draw it through
# FAR_CAMERA_FACES instead (`culling`): 0.38 % of the front camera's pixels of a mug's path come out
# more than 8 levels apart from those of its CAMERA_FACES (0.32 % at 2000 triangles), and a front
# frame took 0.95 ms against 1.05 at 2000 and 1.36 at 4000 (scratch measurements)
CAMERA_FACES, FAR_CAMERA_FACES = 4000, 1000
FAR_CAMERAS = ("front",)
FAR_GROUP = 4  # the far cameras' surface, which no camera draws unless `culling` puts it in view
# The cameras draw the robot's links through twins of their collision meshes that touch nothing and weigh
# nothing (the physics keeps the meshes themselves, in COLLISION_GROUP): the corners welded, so that
# MuJoCo shades them smooth where faces meet at small angles, and at ROBOT_CAMERA_SHARE of their
# triangles (`mesh.fewer_faces`, at least ROBOT_CAMERA_MIN_FACES). The Panda's OBJ files give each
# triangle corners of its own, and Mesa's software renderer pays per corner and per triangle: a front
# frame of a mug's path took 0.77 against 1.04 ms, a wrist frame 1.06 against 1.10; at a third of the
# triangles the hand's top showed facets (scratch measurements, `benchmarks/episode_cost.py` prints the
# cameras' cost with and without the twins)
ROBOT_CAMERA_SHARE, ROBOT_CAMERA_MIN_FACES = 0.5, 100
ROBOT_PRIORITY, TABLE_PRIORITY = 2, 1
TABLE_CENTRE, TABLE_HALF_SIZE = [0.55, 0.0], [0.45, 0.6]  # m: the table top's middle and half its size
# The front camera: 0.75 m from the middle of the workspace (the start and goal at y = -+0.15, the lift
# above them), 20 degrees down, a 38 degree field of view (about 52 cm across there).
FRONT_TARGET = np.array([0.5, 0.0, 0.15])
FRONT_DISTANCE, FRONT_ELEVATION, FRONT_FOVY = 0.75, np.radians(20), 38.0
# The wrist camera, in the hand's frame (z: approach, y: closing): 6 cm beside the palm's underside,
# looking at a point 4 cm beyond the TCP, 75 degree field of view.
WRIST_POSITION, WRIST_TARGET, WRIST_FOVY = np.array([0.06, 0.0, 0.07]), np.array([0.0, 0.0, 0.145]), 75.0


@dataclass
class ObjectModel:
    """An object for simulation: convex parts in its own frame (metres), and optionally the surface the
    cameras see (vertices, faces; same frame): without it they see the convex parts. far_surface: the
    same surface through fewer triangles, which the far cameras (FAR_CAMERAS) draw instead."""

    parts: list[tuple[np.ndarray, np.ndarray]]
    density: float = DENSITY
    surface: tuple[np.ndarray, np.ndarray] | None = None
    far_surface: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class Scene:
    model: mujoco.MjModel
    data: mujoco.MjData
    arm_qpos: np.ndarray  # qpos addresses of the 7 arm joints
    finger_qpos: np.ndarray  # and of the 2 finger joints
    object_qpos: int  # first qpos address of the object's free joint
    object_body: int
    object_geoms: set[int]
    finger_geoms: tuple[set[int], set[int]]  # left, right
    tcp_site: int
    extras: dict = field(default_factory=dict)

    def object_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self.object_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self.object_body]
        return T

    def tcp_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.tcp_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.tcp_site]
        return T


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> list[float]:
    """A MuJoCo camera's xyaxes (image right, image up) for a camera at `position` looking at `target`."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return [*right, *np.cross(right, forward)]


def build_scene(obj: ObjectModel, start_pose: np.ndarray, *, image_size: int = 128,
                finger_friction: float = FRICTION) -> Scene:
    """Compile the scene with the object at `start_pose` (4, 4) and return it ready to step."""
    spec = panda_spec()
    spec.compiler.discardvisual = False  # the URDF's visual meshes are gone already; keep the object's surface
    spec.option.timestep = TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # stable with stiff servos
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = image_size
    spec.visual.global_.offheight = image_size
    for geom in spec.geoms:  # the robot collides with the world, never with itself
        geom.contype, geom.conaffinity = 1, 0
        geom.friction = [finger_friction, TORSIONAL_FRICTION, 0.0001]
        geom.condim = 4
        geom.solref = CONTACT_SOLREF
        geom.priority = ROBOT_PRIORITY
    _camera_twins(spec)  # after the robot's own geoms are set: the twins touch nothing
    world = spec.worldbody
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=TABLE_HALF_SIZE + [0.01], pos=[*TABLE_CENTRE, 0.0],
                   friction=[TABLE_FRICTION, TORSIONAL_FRICTION, 0.0001], priority=TABLE_PRIORITY, group=COLLISION_GROUP)
    world.add_geom(name="table_board", type=mujoco.mjtGeom.mjGEOM_BOX, size=TABLE_HALF_SIZE + [0.02],
                   pos=[*TABLE_CENTRE, -0.02], rgba=[0.55, 0.45, 0.35, 1], contype=0, conaffinity=0)
    world.add_light(pos=[0.5, 0.0, 1.5], dir=[0, 0, -1])
    front = FRONT_TARGET + FRONT_DISTANCE * np.array([np.cos(FRONT_ELEVATION), 0.0, np.sin(FRONT_ELEVATION)])
    world.add_camera(name="front", pos=front, xyaxes=look_at(front, FRONT_TARGET, np.array([0.0, 0.0, 1.0])),
                     fovy=FRONT_FOVY)
    spec.body(HAND_LINK).add_camera(name="wrist", pos=WRIST_POSITION, fovy=WRIST_FOVY,
                                    xyaxes=look_at(WRIST_POSITION, WRIST_TARGET, np.array([0.0, 0.0, -1.0])))
    body = world.add_body(name="object", pos=start_pose[:3, 3], quat=_quat(start_pose[:3, :3]))
    body.add_freejoint(name="object_free")
    for i, (v, f) in enumerate(obj.parts):
        spec.add_mesh(name=f"object_part{i}", uservert=v.astype(np.float64).ravel().tolist(),
                      userface=f.astype(np.int32).ravel().tolist())
        body.add_geom(name=f"object_part{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"object_part{i}",
                      density=obj.density, friction=[FRICTION, TORSIONAL_FRICTION, 0.0001], condim=4,
                      solref=CONTACT_SOLREF, contype=1, conaffinity=1, rgba=OBJECT_COLOUR,
                      group=COLLISION_GROUP if obj.surface is not None else 0)
    far = obj.far_surface if obj.surface is not None else None
    for name, surface, group in (("object_surface", obj.surface, 0), ("object_surface_far", far, FAR_GROUP)):
        if surface is not None:  # what the cameras see: massless, touching nothing
            v, f = surface
            spec.add_mesh(name=name, uservert=np.asarray(v, np.float64).ravel().tolist(),
                          userface=np.asarray(f, np.int32).ravel().tolist())
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, density=0.0, contype=0,
                          conaffinity=0, rgba=OBJECT_COLOUR, group=group)
    model = spec.compile()
    data = mujoco.MjData(model)
    body_id = model.body("object").id
    geoms = lambda b: {g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(b).id}  # noqa: E731
    return Scene(model, data,
                 np.array([model.joint(n).qposadr[0] for n in ARM_JOINTS]),
                 np.array([model.joint(n).qposadr[0] for n in FINGER_JOINTS]),
                 int(model.joint("object_free").qposadr[0]), body_id, geoms("object"),
                 (geoms("panda_leftfinger"), geoms("panda_rightfinger")), model.site("tcp").id)


def _camera_twins(spec) -> None:
    """Give every robot link a twin of its collision mesh for the cameras (see ROBOT_CAMERA_SHARE) and
    put the collision meshes out of the cameras' sight."""
    twins = {}  # mesh name -> its twin's (the fingers share one)
    for body in spec.bodies:
        for geom in list(body.geoms):
            if geom.meshname not in twins:
                mesh = spec.mesh(geom.meshname)
                vertices, faces = _camera_mesh(mesh.file)
                twins[geom.meshname] = spec.add_mesh(name=f"{geom.meshname}_camera", uservert=vertices.ravel().tolist(),
                                                     userface=faces.ravel().tolist(), scale=mesh.scale).name
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=twins[geom.meshname], pos=geom.pos, quat=geom.quat,
                          rgba=geom.rgba, material=geom.material, density=0.0, contype=0, conaffinity=0, group=geom.group)
            geom.group = COLLISION_GROUP


@functools.cache
def _camera_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """The robot mesh file `path` welded and through fewer triangles (see ROBOT_CAMERA_SHARE)."""
    import trimesh

    from ..mesh import fewer_faces

    welded = trimesh.load(path, force="mesh")
    welded.merge_vertices()  # the file's corners differ in their normals only
    vertices, faces = np.asarray(welded.vertices, np.float64), np.asarray(welded.faces, np.int64)
    limit = max(ROBOT_CAMERA_MIN_FACES, int(ROBOT_CAMERA_SHARE * len(faces)))
    return surface_of(vertices, fewer_faces(vertices, faces, limit))


def surface_of(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (vertices, faces) of `faces` over `points`, with only the vertices they use."""
    kept, index = np.unique(faces, return_inverse=True)
    return points[kept], index.reshape(-1, 3)


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q
