"""Source demonstrations: a scripted expert picks an object in MuJoCo and places it at a goal.

The expert chooses antipodal grasps on the canonical mesh (best first, a few distinct ones), plans a
timeline of TCP poses along SE(3) geodesics with minimum-jerk timing (approach, descend, close, lift
20 cm, carry, lower, release, retreat), solves the joint path with the batched IK, replays it in
MuJoCo and keeps the first grasp whose rollout passes the success criteria. What the simulation did
is recorded: object poses T_i, TCP poses g_i, finger opening, joints q_i, the commanded actions,
and the two contacts as surface points of the canonical mesh (face id + barycentric coordinates).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from . import se3
from .atomic import write_npz
from .cache import cache_dir
from .errors import SlipdiffError
from .grasp import (REJECTIONS, TABLE_CLEARANCE, THIN_PART_CLEARANCE, Grasp, antipodal_grasps, half_turn,
                    lowest_hand_point, opening_for)
from .ik import solve_path
from .defaults import METRES_PER_UNIT
from .mesh import Mesh
from .robot import GRIP_SQUEEZE, MAX_OPENING, load_panda
from .sim import ObjectModel, build_scene, convex_parts, replay
from .sim.clearance import robot_collision
from .sim.replay import actions_from_targets, targets_from_actions
from .sim.validate import gripping_frames
from .sim.criteria import CONTACT_TOLERANCE, PHASE_NAMES, Phases, judge, phases_from_heights

FPS = 20.0
# a source demo's pads touch within this share of the contact tolerance of its planned contacts, so
# that its variants, whose contacts move a little more, still meet it (else the best grasp that held)
DEMO_CONTACT_MARGIN = 0.5
APPROACH = 0.10  # m above the grasp, along the approach axis
REST_TOLERANCE_DEGREES = 1.0  # a mesh whose nearest resting pose is within this of its own stands as given
# A resting pose that tips at a smaller tilt rolls away (a tube on its side: 180/N for an N-gon; the real
# spacer, rotor, link and fandisk as drawn: 0.6 to 4.5); the built-in screw on its thread end (8.5) stands.
MIN_TIPPING_DEGREES = 6.0
LIFT = 0.20  # m
# Phase name and duration (s); 15 s in all, 300 steps at 20 Hz.
PHASES = tuple(zip(PHASE_NAMES, (3.0, 1.5, 1.2, 2.0, 3.0, 2.0, 0.7, 1.6)))
# The fingers close in the first 2/3 of the close phase and then hold, so the part settles in the
# pinch before the lift starts (slip is judged from the end of the close phase).
CLOSING_SHARE = 2 / 3


@dataclass
class Layout:
    """Where the object starts and where it goes on the table (robot base frame, m, rad)."""

    start_xy: tuple[float, float] = (0.5, -0.15)
    goal_xy: tuple[float, float] = (0.5, 0.15)
    goal_yaw: float = 0.5


def metres_per_unit(mesh: Mesh) -> float:
    """Metres per input unit: from the unit's name, or the number a unit-less file was given."""
    if isinstance(mesh.units, (int, float)) and mesh.units > 0:
        return float(mesh.units)
    if mesh.units not in METRES_PER_UNIT:
        raise SlipdiffError(f"{mesh.name}: the mesh's units are unknown; set them (one of {', '.join(METRES_PER_UNIT)}, "
                            "or its size in metres)")
    return METRES_PER_UNIT[mesh.units]


def object_points(mesh: Mesh, vertices: torch.Tensor | None = None) -> np.ndarray:
    """Vertices (unit frame; default the canonical ones) in the object's frame, in metres."""
    v = mesh.vertices if vertices is None else vertices
    return (mesh.to_input_units(v.detach().to(torch.float64)) * metres_per_unit(mesh)).cpu().numpy()


def resting_turn(mesh: Mesh) -> np.ndarray:
    """The smallest rotation (3, 3) that brings `mesh` from its own orientation to the nearest pose it
    rests in on a flat table (identity when it stands as given).

    Quasi-static: trimesh's stable poses of the convex hull about the centre of mass; the one whose
    downward direction is nearest the mesh's -z is the pose it tips into (MuJoCo lets the CGAL anchor
    fall 20.3 degrees; this gives 20.4). Poses it leaves at a tilt under MIN_TIPPING_DEGREES (a tube
    lying on its side rolls away when it is put down) are passed over for the nearest steadier one.
    """
    tm = mesh.to_trimesh()
    poses, _ = trimesh.poses.compute_stable_poses(tm)
    margins = np.array([tipping_margin(tm, T) for T in poses])
    steady = margins >= MIN_TIPPING_DEGREES if (margins >= MIN_TIPPING_DEGREES).any() else margins == margins.max()
    down = np.array([T[:3, :3].T @ [0.0, 0.0, -1.0] for T in poses])
    nearest = down[int(np.argmax(np.where(steady, -down[:, 2], -np.inf)))]
    if -nearest[2] >= np.cos(np.radians(REST_TOLERANCE_DEGREES)):
        return np.eye(3)
    # the turn that tips it over onto that face, without any spin about z
    down = torch.as_tensor(nearest / np.linalg.norm(nearest))
    return se3.turn_onto(down, torch.tensor([0.0, 0.0, -1.0], dtype=down.dtype)).numpy()


def tipping_margin(tm: trimesh.Trimesh, pose: np.ndarray) -> float:
    """Degrees that `tm`, resting in `pose` (a stable pose of trimesh's), can be tilted before it tips:
    the least angle, seen from the centre of mass, between straight down and an edge of the support
    polygon. About 180/N for an N-gon prism lying on a facet, 0 where it rests on a line or a point."""
    from scipy.spatial import ConvexHull, QhullError

    points = trimesh.transform_points(tm.convex_hull.vertices, pose)
    com = trimesh.transform_points(tm.center_mass[None], pose)[0]
    low = points[:, 2].min()
    base = points[points[:, 2] < low + 1e-4 * float(tm.extents.max()), :2]
    try:
        edges = ConvexHull(base).equations  # (k, 3): inside where normal . xy + offset <= 0
    except (QhullError, ValueError):
        return 0.0
    inside = -float((edges[:, :2] @ com[:2] + edges[:, 2]).max())
    return float(np.degrees(np.arctan2(max(inside, 0.0), com[2] - low)))


def turned_to_rest(mesh: Mesh) -> tuple[Mesh, float]:
    """`mesh` turned (about its unit frame's origin) into the pose it rests in, and the angle in
    degrees (0: it stands as given, and is returned unchanged). A demo of an object that tips over as
    it is put down would plan its grasp on a pose the object is not in."""
    turn = resting_turn(mesh)
    angle = float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1))))
    if angle == 0.0:
        return mesh, 0.0
    turned = replace(mesh, vertices=mesh.vertices @ torch.as_tensor(turn).T)
    turned.repairs = mesh.repairs + [f"turned {angle:.1f} degrees into the pose it rests in (as given, it tips over)"]
    return turned, angle


def rest_pose(points: np.ndarray, xy, yaw: float) -> np.ndarray:
    """Object-to-world pose with the lowest point on the table and the footprint's centre at xy."""
    lo, hi = points.min(0), points.max(0)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = np.array([xy[0], xy[1], 0.0]) - T[:3, :3] @ centre
    return T


@dataclass
class Plan:
    tcp: np.ndarray  # (T, 4, 4) world
    fingers: np.ndarray  # (T,) target per finger (m)
    phase: np.ndarray  # (T,) index into PHASES
    phases: Phases


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def plan_pick_and_place(start: np.ndarray, goal: np.ndarray, grasp: np.ndarray, width: float, home_tcp: np.ndarray,
                        fps: float = FPS) -> Plan:
    """TCP timeline from home through the grasp of the object at `start` to its release at `goal`."""
    back = np.eye(4)
    back[2, 3] = -APPROACH
    up = np.eye(4)
    up[2, 3] = LIFT
    at_start, at_goal = start @ grasp, goal @ grasp
    ways = {"approach": (home_tcp, at_start @ back), "descend": (at_start @ back, at_start),
            "close": (at_start, at_start), "lift": (at_start, up @ at_start), "carry": (up @ at_start, up @ at_goal),
            "lower": (up @ at_goal, at_goal), "release": (at_goal, at_goal), "retreat": (at_goal, at_goal @ back)}
    open_half = opening_for(width) / 2
    closed_half = width / 2 - GRIP_SQUEEZE
    poses, fingers, phase, ends = [], [], [], {}
    for k, (name, seconds) in enumerate(PHASES):
        n = int(round(seconds * fps))
        s = min_jerk(np.arange(1, n + 1) / n)
        a, b = (torch.as_tensor(w) for w in ways[name])
        poses.append(se3.geodesic(a, b, torch.as_tensor(s)).numpy())
        if name == "close":
            closing = min_jerk(np.minimum(np.arange(1, n + 1) / (n * CLOSING_SHARE), 1.0))
            fingers.append(open_half + (closed_half - open_half) * closing)
        elif name == "release":
            fingers.append(closed_half + (open_half - closed_half) * s)
        else:
            fingers.append(np.full(n, closed_half if name in ("lift", "carry", "lower") else open_half))
        phase.append(np.full(n, k))
        ends[name] = sum(len(p) for p in poses) - 1
    phases = Phases(closed=ends["close"], lifted=ends["lift"], lowered=ends["lower"], end=ends["retreat"])
    return Plan(np.concatenate(poses), np.concatenate(fingers), np.concatenate(phase), phases)


def planned_object_path(plan: Plan, start: np.ndarray, goal: np.ndarray, grasp: np.ndarray) -> np.ndarray:
    """(T, 4, 4) where the object should be in each frame of `plan`: at the start until the hand has
    closed, then in the hand (TCP times the grasp's inverse), at the goal once it is lowered."""
    path = plan.tcp @ np.linalg.inv(grasp)
    path[:plan.phases.closed + 1] = start
    path[plan.phases.lowered + 1:] = goal
    return path


@dataclass
class Demo:
    """One recorded pick-and-place of an object (world = robot base frame, metres)."""

    name: str
    fps: float
    object_poses: np.ndarray  # (T, 4, 4) T_i
    tcp_poses: np.ndarray  # (T, 4, 4) g_i
    opening: np.ndarray  # (T,) measured pad-to-pad distance
    joints: np.ndarray  # (T, 9) measured: 7 arm joints, 2 fingers
    actions: np.ndarray  # (T, 9) commanded after observing frame t: the joint and finger targets of frame t + 1
    phase: np.ndarray  # (T,) index into PHASES
    phases: Phases
    grasp: np.ndarray  # (4, 4) TCP in the object frame
    width: float  # between the contacts, m
    contact_faces: np.ndarray  # (2,) canonical mesh faces of the +y and -y finger contacts
    contact_barycentric: np.ndarray  # (2, 3)
    contact_points: np.ndarray  # (2, 3) object frame
    start_pose: np.ndarray  # (4, 4)
    goal_pose: np.ndarray  # (4, 4)
    centre: np.ndarray  # (3,) object centre in its frame, for the placement error
    metres_per_unit: float  # the mesh's input units to metres
    figures: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.phase)

    @property
    def targets(self) -> tuple[np.ndarray, np.ndarray]:
        """The commanded path frame by frame: joint targets (T, 7) and per-finger targets (T,), from
        where the robot stood at frame 0 (see `sim.replay.targets_from_actions`)."""
        return targets_from_actions(self.joints[0], self.actions)

    def save(self, path) -> Path:
        """Write the demo as one .npz file, atomically."""
        data = asdict(self)
        meta = {"name": data.pop("name"), "fps": data.pop("fps"), "width": data.pop("width"),
                "metres_per_unit": data.pop("metres_per_unit"), "phases": data.pop("phases"),
                "figures": data.pop("figures")}
        return write_npz(path, meta=json.dumps(meta), **data)

    @classmethod
    def load(cls, path) -> Demo:
        try:
            with np.load(path) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: data[k] for k in data.files if k != "meta"}
        except (OSError, ValueError, KeyError) as exc:
            raise SlipdiffError(f"{path}: not a slipdiff demo file ({exc})") from None
        meta["phases"] = Phases(**meta["phases"])
        return cls(**meta, **arrays)


def _oriented(grasp: Grasp, start: np.ndarray) -> Grasp:
    """The same grasp turned half a turn about the approach if that keeps the wrist nearer home."""
    return grasp if (start[:3, :3] @ grasp.pose[:3, 0])[0] >= 0 else half_turn(grasp)


def _distinct(grasps: list[Grasp], count: int) -> list[Grasp]:
    """The best grasps that differ from each other by 1 cm or 20 degrees."""
    chosen = []
    for g in grasps:
        if all(np.linalg.norm(g.pose[:3, 3] - c.pose[:3, 3]) > 0.01
               or abs(g.pose[:3, 1] @ c.pose[:3, 1]) < np.cos(np.radians(20)) for c in chosen):
            chosen.append(g)
        if len(chosen) == count:
            break
    return chosen


def record_demo(mesh: Mesh, *, fps: float = FPS, layout: Layout = Layout(), attempts: int = 6,
                seed: int = 0) -> Demo:
    """Record one successful pick-and-place of `mesh` (at its real size) with the scripted expert: the
    fingertips TABLE_CLEARANCE above the table, or THIN_PART_CLEARANCE where no grasp held so and the
    table's margin limited the grasps tried (a part thinner than the pads reach); the demo's figures
    say which (`table_clearance_m`)."""
    if not np.allclose(resting_turn(mesh), np.eye(3)):
        raise SlipdiffError(f"{mesh.name}: the mesh does not rest as it is oriented (it would tip over on the table); "
                            "turn it first with slipdiff.demo.turned_to_rest")
    try:
        return _record(mesh, fps, layout, attempts, seed, TABLE_CLEARANCE)
    except _NoDemo as first:
        if not first.table_limited:  # a lower margin would search the same grasps again
            raise SlipdiffError(f"{mesh.name}: {first.reason}") from None
        try:
            return _record(mesh, fps, layout, attempts, seed, THIN_PART_CLEARANCE)
        except _NoDemo as lower:
            thin = f"{THIN_PART_CLEARANCE * 1000:.0f} mm"
            also = (f"so too with the fingertips {thin} above it" if lower.stage == first.stage
                    else f"with the fingertips {thin} above the table: {lower.reason}")
            raise SlipdiffError(f"{mesh.name}: {first.reason}; {also}") from None


class _NoDemo(Exception):
    """Why `_record` found no demo: `reason` (a sentence without the mesh's name), `stage` ("search":
    no grasp fits; "simulation": none held) and whether the table's margin limited the grasps tried."""

    def __init__(self, reason: str, stage: str, table_limited: bool):
        super().__init__(reason)
        self.reason, self.stage, self.table_limited = reason, stage, table_limited


def _record(mesh: Mesh, fps: float, layout: Layout, attempts: int, seed: int, clearance: float) -> Demo:
    """`record_demo` with the fingertips `clearance` above the table."""
    points = object_points(mesh)
    faces = mesh.faces.cpu().numpy()
    surface = trimesh.Trimesh(points, faces, process=False)
    start = rest_pose(points, layout.start_xy, 0.0)
    goal = rest_pose(points, layout.goal_xy, layout.goal_yaw)
    centre = (points.min(0) + points.max(0)) / 2
    rejected = Counter()
    table = points[:, 2].min()
    grasps = antipodal_grasps(surface, table_height=table, seed=seed, rejected=rejected,
                              clearance=clearance)
    if not grasps:
        why = ", ".join(f"{REJECTIONS[k]}: {n}" for k, n in rejected.most_common())
        raise _NoDemo(f"no collision-free antipodal grasp fits the Franka hand (opening <= {MAX_OPENING * 100:.0f} cm, "
                      f"fingertips {clearance * 1000:.0f} mm above the table); of the contacts tried: "
                      f"{why or 'no surface faces sideways'}", "search", rejected["too_low"] > 0)
    obj = ObjectModel(convex_parts(points, faces))
    panda = load_panda()
    home_tcp = panda.fk(panda.home).numpy()
    causes = Counter()
    held = []  # (contact offset, demo) of grasps that held
    for grasp in _distinct([_oriented(g, start) for g in grasps], attempts):
        plan = plan_pick_and_place(start, goal, grasp.pose, grasp.width, home_tcp, fps)
        path = solve_path(panda, torch.as_tensor(plan.tcp)[None])
        if not bool(path.ok[0]):
            causes["ik"] += 1
            continue
        q = path.q[0].numpy()
        scene = build_scene(obj, start)
        hit = robot_collision(scene, q, plan.fingers, planned_object_path(plan, start, goal, grasp.pose),
                              gripping_frames(plan.phase))
        if hit is not None:
            causes["collision"] += 1
            continue
        rollout = replay(scene, q, plan.fingers, fps=fps)
        verdict = judge(rollout, plan.phases, grasp.contacts, goal, centre)
        if not verdict.success:
            causes[verdict.cause] += 1
            continue
        demo = Demo(mesh.name, fps, rollout.object_poses, rollout.tcp_poses, rollout.qpos[:, 7:].sum(1),
                    rollout.qpos, actions_from_targets(q, plan.fingers), plan.phase, plan.phases, grasp.pose, grasp.width, grasp.faces,
                    grasp.barycentric, grasp.contacts, start, goal, centre, metres_per_unit(mesh),
                    {"grasps_tried": sum(causes.values()) + len(held) + 1, "table_clearance_m": clearance,
                     **verdict.figures})
        offset = verdict.figures["contact_offset_m"]
        if offset <= DEMO_CONTACT_MARGIN * CONTACT_TOLERANCE:
            return demo
        held.append((offset, demo))  # it held, but its pads touch far from the planned contacts
    if held:
        return min(held, key=lambda h: h[0])[1]
    lifted = any(lowest_hand_point(g.pose, opening_for(g.width)) < table + clearance + 1e-4 for g in grasps)
    raise _NoDemo(f"none of the {sum(causes.values())} best grasps held in simulation "
                  f"({', '.join(f'{k}: {v}' for k, v in causes.items())})", "simulation", rejected["too_low"] > 0 or lifted)


# Bump when recording changes, so cached demos are recorded again (9: levelled closing on drafted sides;
# 10: rolled out on the table's plane, `sim.scene`).
DEMO_FORMAT = 10


def cached_demo(mesh: Mesh, *, fps: float = FPS, layout: Layout = Layout(), seed: int = 0) -> Demo:
    """`record_demo`, kept on disk by a hash of the mesh and settings (the set-up fills it for built-ins)."""
    key = hashlib.sha256(object_points(mesh).round(9).tobytes() + mesh.faces.cpu().numpy().tobytes()
                         + repr((fps, layout, seed, DEMO_FORMAT)).encode()).hexdigest()[:24]
    path = cache_dir() / "demos" / f"{mesh.name}-{key}.npz"
    if path.exists():
        return Demo.load(path)
    demo = record_demo(mesh, fps=fps, layout=layout, seed=seed)
    demo.save(path)
    return demo


def demo_from_trajectory(mesh: Mesh, fps: float, object_poses: np.ndarray, joints: np.ndarray,
                         actions: np.ndarray | None = None, name: str | None = None) -> Demo:
    """A source demo from a recorded trajectory (e.g. teleoperation): object poses (T, 4, 4) in the robot
    base frame and joints (T, 9) (7 arm joints and 2 fingers).

    What the scripted expert knows is inferred: the phases from the object's height
    (`sim.criteria.phases_from_heights`); the contacts are the mesh points nearest to
    the two pads at the closing frame; approach is where the hand is more than APPROACH from that
    grasp, descend the rest until the fingers start to close.
    """
    import igl

    T = len(object_poses)
    if T < 10 or joints.shape != (T, 9):
        raise SlipdiffError(f"a source trajectory needs T >= 10 object poses and (T, 9) joints, got {object_poses.shape} "
                            f"and {joints.shape}")
    panda = load_panda()
    tcp = panda.fk(torch.as_tensor(joints[:, :7], dtype=torch.float64)).numpy()
    opening = joints[:, 7:].sum(1)
    phases = phases_from_heights(object_poses[:, 2, 3])
    if phases is None:
        raise SlipdiffError("the object is never lifted in this trajectory: not a pick-and-place")
    closed, lifted = phases.closed, phases.lifted
    lowered = min(phases.lowered + 1, T - 1)  # a recorded demo's placement: the first frame it is down
    phases = replace(phases, lowered=lowered)
    grasp = np.linalg.inv(object_poses[closed]) @ tcp[closed]
    pads = np.array([[0.0, opening[closed] / 2, 0.0], [0.0, -opening[closed] / 2, 0.0]])
    points = object_points(mesh)
    faces = mesh.faces.cpu().numpy()
    _, face, contacts = igl.point_mesh_squared_distance(pads @ grasp[:3, :3].T + grasp[:3, 3], points, faces)
    bary = trimesh.triangles.points_to_barycentric(points[faces[face]], contacts)
    relative = np.linalg.inv(object_poses) @ tcp
    far = np.linalg.norm(relative[:, :3, 3] - grasp[:3, 3], axis=1) > APPROACH
    closing = np.flatnonzero(np.diff(opening[:closed + 1]) < -1e-4)
    close_start = int(closing[0]) if closing.size else closed
    near = np.flatnonzero(~far[:close_start])
    first_near = int(near[0]) if near.size else close_start
    phase = np.full(T, 7)  # retreat, unless one of the below
    phase[:first_near] = 0
    phase[first_near:close_start] = 1
    phase[close_start:closed + 1] = 2
    phase[closed + 1:lifted + 1] = 3
    phase[lifted + 1:lowered + 1] = 4  # carry and lower are one phase here
    opening_after = np.flatnonzero(np.diff(opening[lowered:]) > 1e-4)
    release_end = lowered + (int(opening_after[-1]) + 1 if opening_after.size else 0)
    phase[lowered + 1:release_end + 1] = 6
    actions = actions if actions is not None else np.concatenate([joints[1:], joints[-1:]])
    centre = (points.min(0) + points.max(0)) / 2
    return Demo(name or mesh.name, fps, object_poses, tcp, opening, joints, actions, phase,
                phases, grasp,
                float(np.linalg.norm(contacts[0] - contacts[1])), face, bary, contacts, object_poses[0],
                object_poses[-1], centre, metres_per_unit(mesh), {"inferred": True})
