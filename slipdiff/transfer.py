"""Trajectory transfer from a source demonstration to shape variants: the paper's two stages, batched.

Stage 1 warps the object path: offsets D_i = S(s_i)^-1 T_i from the unit-speed SE(3) geodesic S
between the demo's start and goal poses are re-applied along the variant's geodesic S', whose start
and goal sit on the variant's own support (its lowest point stays on the table).
Stage 2 carries the grasp: the contacts map through Phi, the grasp frame turns with the deformation's
local frame at the contacts and then so that its closing axis keeps its angles to the contact normals
(it turns as the normals' bisector turns; on a thin wall the line between the mapped contacts is
ill-conditioned, a 1 mm slide tilts it by 14 degrees on a 4 mm wall, while the normals are not), the TCP
keeps its offset from the contacts' midpoint, and the opening follows the new width. The same
correction C = G' G^-1 (object frame) moves every object-relative hand pose, so descent and retreat
come along; g'_i = T'_i C T_i^-1 g_i. The approach leaves from the source's first hand pose, so every
transferred demo starts where the robot stands.

Stage 2 comes in two kinds (`stage2=`): "paper" is the paper's literal one, g'_i = T'_i T_i^-1 g_i (the
hand keeps its pose relative to the object and the fingers their commands; C is the identity);
"slipdiff" (the default) is the one above, which does more than the paper: it re-centres and turns
the grasp on the mapped contacts and widens or narrows the fingers, and, where the mapped grasp
collides, raises it along its approach (a grasp whose fingertips only meet the table, or a wider
part of the variant below the contacts; the mapped contacts stay on the pads) or else replaces it
by a nearby antipodal grasp on the variant (new contacts, not the mapped ones).
`Transfer.grasp_changes` says per variant which of these happened: kept, adjusted, raised or
replaced. Before any simulation both kinds check contact normals that leave the friction cone after
the deformation (a curvature change) and hand-object collisions.
Stages 1 and 2 are torch ops, differentiable in the variant's vertices (and so in edit parameters).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np
import roma
import torch
import trimesh

from . import se3
from .correspondence import face_normals, local_frames, map_points, surface_samples
from .demo import APPROACH, PHASES, Demo, min_jerk
from .devices import resolve_device
from .errors import SlipdiffError
from .grasp import (GRASP_SAMPLES, MAX_NORMAL_ANGLE, TABLE_CLEARANCE, antipodal_grasps, clear_of_table, half_turn, hand_boxes,
                    hand_points, hand_collides, lowest_hand_point, opening_for, pad_misses, points_in_boxes, points_in_fingers)
from .ik import PathResult, solve_path
from .mesh import Mesh
from .robot import GRIP_SQUEEZE, MAX_OPENING, PAD_HALF_LENGTH, Panda, load_panda
from .sim.criteria import rotation_angle

SAMPLES = 1500  # canonical surface points carried to each variant for collision checks
ADJUST_RADIUS = 0.02  # m: how far a replacement grasp may be from the mapped one
RAISE_STEP = 0.001  # m: a colliding grasp is tried this much further back along its approach at a time
OPEN_PHASES = {"approach", "descend", "retreat"}
CONTACT_GAP = 0.002  # m: surface this close to a pad counts as touching it
STAGE2 = ("slipdiff", "paper")
# a grasp counts as kept (the paper's Stage 2) while slipdiff's correction stays within these
KEPT_TRANSLATION, KEPT_ANGLE, KEPT_WIDTH = 0.001, np.radians(1.0), 0.001  # m, rad, m
GRASP_CHANGES = ("kept", "adjusted", "raised", "replaced")


@dataclass
class Transfer:
    """Transferred demonstrations for B variants (world = robot base frame, metres)."""

    object_poses: torch.Tensor  # (B, T, 4, 4) T'_i
    tcp_poses: torch.Tensor  # (B, T, 4, 4) g'_i
    fingers: torch.Tensor  # (B, T) finger targets (m each)
    grasp: torch.Tensor  # (B, 4, 4) TCP in the object frame at the grasp
    width: torch.Tensor  # (B,) between the mapped contacts
    contacts: torch.Tensor  # (B, 2, 3) object frame
    start: torch.Tensor  # (B, 4, 4)
    goal: torch.Tensor  # (B, 4, 4)
    contact_faces: torch.Tensor  # (B, 2) canonical face ids (changed where the grasp was adjusted)
    contact_barycentric: torch.Tensor  # (B, 2, 3)
    curvature_change: torch.Tensor  # (B,) bool: the mapped contacts left the friction cone
    replaced: torch.Tensor  # (B,) bool: a nearby grasp replaced the mapped one
    raised: torch.Tensor  # (B,) bool: the mapped grasp was raised along its approach to clear the table
    grasp_changes: list = field(default_factory=list)  # per variant: one of GRASP_CHANGES
    samples: tuple[torch.Tensor, torch.Tensor] | None = None  # canonical surface samples (face ids, barycentric)
    collision: torch.Tensor | None = None  # (B, T) bool, from `check_collisions`
    joints: PathResult | None = None  # from `solve_joints`
    seconds: dict = field(default_factory=dict)

    def causes(self) -> list[str | None]:
        """Per variant: None when transfer and IK succeeded, else 'ik' or 'collision'."""
        out = []
        for b in range(self.tcp_poses.shape[0]):
            if self.joints is not None and not bool(self.joints.ok[b]):
                out.append("ik")
            elif self.collision is not None and bool(self.collision[b].any()):
                out.append("collision")
            else:
                out.append(None)
        return out


def _metric(mesh: Mesh, vertices: torch.Tensor, demo: Demo) -> torch.Tensor:
    return mesh.to_input_units(vertices.to(torch.float64)) * demo.metres_per_unit


def _turn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotations (B, 3, 3) that turn unit vectors a (B, 3) onto b (B, 3)."""
    axis = torch.linalg.cross(a, b, dim=-1)
    s, c = axis.norm(dim=-1), (a * b).sum(-1)
    return roma.rotvec_to_rotmat(axis / s.clamp_min(1e-12)[..., None] * torch.atan2(s, c)[..., None])


def _bisector(normals: torch.Tensor) -> torch.Tensor:
    """(B, 3) the closing direction that makes equal angles with both contact normals (B, 2, 3)."""
    d = normals[:, 0] - normals[:, 1]
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def stage1(demo: Demo, support_shift: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Object paths (B, T, 4, 4) of the variants, their start and goal poses; support_shift (B,) in m."""
    T = torch.as_tensor(demo.object_poses, dtype=support_shift.dtype)
    s = torch.linspace(0, 1, T.shape[0], dtype=T.dtype)
    offsets = se3.inverse(se3.geodesic(T[0], T[-1], s)) @ T
    shift = se3.translation(torch.stack([torch.zeros_like(support_shift), torch.zeros_like(support_shift), support_shift], -1))
    start, goal = T[0] @ shift, T[-1] @ shift
    return se3.geodesic(start, goal, s) @ offsets, start, goal


def map_grasp(demo: Demo, points: torch.Tensor, rotations: torch.Tensor, faces: torch.Tensor, canonical: torch.Tensor):
    """The mapped grasp G' (B, 4, 4) in the object frame, the mapped contacts (B, 2, 3) and the width (B,)."""
    dtype = points.dtype
    G = torch.as_tensor(demo.grasp, dtype=dtype)
    cf, cb = torch.as_tensor(demo.contact_faces), torch.as_tensor(demo.contact_barycentric)
    c0 = map_points(canonical[None], faces, cf, cb)[0]
    c1 = map_points(points, faces, cf, cb)
    R_c = roma.special_procrustes(local_frames(rotations.to(dtype), faces, cf, cb).sum(1))
    width = (c1[:, 0] - c1[:, 1]).norm(dim=-1)
    turn = _turn(_bisector(face_normals(canonical[None], faces, cf)).expand_as(c1[:, 0]), _bisector(face_normals(points, faces, cf)))
    R_g = R_c @ G[:3, :3]
    R = _turn(R_g[..., 1], turn @ G[:3, 1]) @ R_g
    offset = G[:3, :3].T @ (G[:3, 3] - c0.mean(0))  # the TCP relative to the contacts' midpoint
    return se3.make(R, c1.mean(1) + (R @ offset[:, None])[..., 0]), c1, width


def transfer(demo: Demo, mesh: Mesh, vertices: torch.Tensor, rotations: torch.Tensor, *, stage2: str = "slipdiff",
             adjust: bool = True) -> Transfer:
    """Carry `demo` (recorded on `mesh`) to variants with `vertices` (B, N, 3) and local frames (B, N, 3, 3).

    Vertices are in the mesh's unit frame, as the deformation returns them. stage2: "slipdiff" or
    "paper" (see the module's notes); adjust=False keeps slipdiff's mapped grasp where it collides.
    """
    if stage2 not in STAGE2:
        raise SlipdiffError(f"unknown Stage 2 {stage2!r}; choose one of {', '.join(STAGE2)}")
    t0 = time.perf_counter()
    faces = mesh.faces
    canonical = _metric(mesh, mesh.vertices, demo)
    points = _metric(mesh, vertices, demo)
    shift = canonical[:, 2].min() - points[..., 2].amin(-1)
    objects, start, goal = stage1(demo, shift)
    t1 = time.perf_counter()
    grasp, contacts, width = map_grasp(demo, points, rotations, faces, canonical)
    B = points.shape[0]
    G = torch.as_tensor(demo.grasp, dtype=points.dtype)
    if stage2 == "paper":
        grasp, adjust = G.expand(B, 4, 4).clone(), False
    cf = torch.as_tensor(demo.contact_faces).expand(B, 2).clone()
    cb = torch.as_tensor(demo.contact_barycentric).expand(B, 2, 3).clone()
    normals = face_normals(points, faces, cf[0])
    y = grasp[:, :3, 1]
    cones = torch.maximum(torch.arccos((normals[:, 0] * y).sum(-1).clamp(-1, 1)),
                          torch.arccos((-normals[:, 1] * y).sum(-1).clamp(-1, 1)))
    curvature = cones > MAX_NORMAL_ANGLE
    replaced, raised = torch.zeros(B, dtype=torch.bool), torch.zeros(B, dtype=torch.bool)
    t2 = time.perf_counter()
    samples = surface_samples(mesh, SAMPLES)
    if adjust:
        # A replacement grasp is a new choice, not a function of the edit: it carries no gradient.
        grasp, contacts, width = grasp.clone(), contacts.clone(), width.clone()
        pads = surface_samples(mesh, GRASP_SAMPLES)  # the very points the demo's grasp search checked its pads on
        collides = _grasp_collides(mesh, samples, pads, points, grasp, width)
        clearance = demo.figures.get("table_clearance_m", TABLE_CLEARANCE)  # as the demo's grasp was found
        for b in torch.nonzero(collides & ~curvature)[:, 0].tolist():
            higher = _raised(mesh, samples, pads, points[b:b + 1], grasp[b], width[b:b + 1], contacts[b], clearance)
            if higher is not None:
                grasp[b], collides[b], raised[b] = higher, False, True
        for b in torch.nonzero(curvature | collides)[:, 0].tolist():
            found = _nearby_grasp(points[b].detach(), faces, grasp[b].detach(), clearance)
            if found is not None:
                grasp[b] = torch.as_tensor(found.pose, dtype=grasp.dtype)
                contacts[b] = torch.as_tensor(found.contacts, dtype=contacts.dtype)
                width[b] = found.width
                cf[b], cb[b] = torch.as_tensor(found.faces), torch.as_tensor(found.barycentric)
                replaced[b] = True
    t3 = time.perf_counter()
    correction = grasp @ se3.inverse(G)
    source_obj = torch.as_tensor(demo.object_poses, dtype=points.dtype)
    in_object = se3.inverse(source_obj) @ torch.as_tensor(demo.tcp_poses, dtype=points.dtype)
    tcp = _from_start(demo, objects @ correction[:, None] @ in_object)
    fingers = torch.as_tensor(demo.targets[1], dtype=points.dtype)[None].expand(B, -1)
    if stage2 == "slipdiff":
        fingers = fingers + (width[:, None] - demo.width) / 2
        fingers = torch.cat([fingers[:, :demo.phases.lowered + 1], fingers[:, demo.phases.lowered + 1:] + _held_drift(demo)], 1)
        fingers = fingers.clamp(-GRIP_SQUEEZE, MAX_OPENING / 2)
    out = Transfer(objects, tcp, fingers, grasp, width, contacts, start, goal, cf, cb, curvature, replaced, raised, samples)
    out.grasp_changes = _grasp_changes(correction.detach(), width.detach() - demo.width, raised, replaced, stage2)
    out.seconds = {"stage1": t1 - t0, "stage2": (t2 - t1) + (time.perf_counter() - t3), "checks_and_adjust": t3 - t2}
    return out


def _held_drift(demo: Demo) -> float:
    """How far the object moved along the closing axis in the source demo's hand while held (it
    slides within the slip tolerance). The hand opens this much wider to release and retreat: the
    path up is the source's, relative to where the object came to lie, so one pad is that much
    nearer the wall it let go of (a finger inside a narrower mug's wall then scrapes it)."""
    in_object = np.linalg.inv(demo.object_poses) @ demo.tcp_poses
    closed, lowered = in_object[demo.phases.closed], in_object[demo.phases.lowered]
    return float(abs((lowered[:3, 3] - closed[:3, 3]) @ closed[:3, 1]))


def _grasp_changes(correction: torch.Tensor, width_change: torch.Tensor, raised: torch.Tensor, replaced: torch.Tensor,
                   stage2: str) -> list[str]:
    """Per variant, what Stage 2 did to the grasp: kept (the paper's: the hand keeps its pose in the
    object frame), adjusted (re-centred, turned or a new opening), raised, or replaced."""
    if stage2 == "paper":
        return ["kept"] * len(correction)
    moved = correction[:, :3, 3].norm(dim=-1) > KEPT_TRANSLATION
    turned = torch.as_tensor(rotation_angle(correction[:, :3, :3].numpy())) > KEPT_ANGLE
    widened = width_change.abs() > KEPT_WIDTH
    return ["replaced" if bool(replaced[b]) else "raised" if bool(raised[b])
            else "adjusted" if bool(moved[b] | turned[b] | widened[b]) else "kept" for b in range(len(correction))]


def _from_start(demo: Demo, tcp: torch.Tensor) -> torch.Tensor:
    """The approach phase re-timed from the source's first hand pose to the transferred pre-grasp.

    The robot starts where the source demo started, whatever the variant; the corrected object-relative
    path takes over when the approach ends.
    """
    steps = np.flatnonzero(demo.phase == 0)
    if len(steps) < 2:
        return tcp
    s = torch.as_tensor(min_jerk(np.linspace(0.0, 1.0, len(steps))), dtype=tcp.dtype)
    start = torch.as_tensor(demo.tcp_poses[steps[0]], dtype=tcp.dtype).expand(tcp.shape[0], 4, 4)
    approach = se3.geodesic(start, tcp[:, steps[-1]], s)
    return torch.cat([approach, tcp[:, steps[-1] + 1:]], 1) if steps[0] == 0 else tcp


def _grasp_collides(mesh, samples, pads, points, grasp, width) -> torch.Tensor:
    """(B,) the open hand at the grasp, swept along the approach, meets the variant (at the points
    `samples`) or comes within 1 mm of the table (the variant's lowest point), or a pad sits on an edge
    (at the denser points `pads`: those the demo's grasp was checked on, carried onto the variant, so an
    unchanged shape keeps its grasp; other samples as dense put a pad near an edge on or off it)."""
    surface = map_points(points.detach(), mesh.faces, *samples).numpy()
    dense = map_points(points.detach(), mesh.faces, *pads).numpy()
    table = points.detach()[..., 2].amin(-1)
    out = torch.zeros(points.shape[0], dtype=torch.bool)
    for b in range(points.shape[0]):
        G, w = grasp[b].detach().numpy(), float(width[b])
        opening = opening_for(w)
        out[b] = hand_collides(surface[b], G, opening, sweep=APPROACH) or pad_misses(dense[b], G, w) \
            or lowest_hand_point(G, opening) < float(table[b]) + 0.001
    return out


def _raised(mesh, samples, pads, points, grasp, width, contacts, clearance) -> torch.Tensor | None:
    """The colliding `grasp` of one variant moved back along its approach, past the table's clearance
    and then RAISE_STEP at a time, until the open hand meets neither the variant nor the table (a
    narrower variant's fingertips that would land on a wider part below the contacts, or on the
    table); None where clearing the table alone moves it too far (`clear_of_table`) or the steps past it
    would take the mapped contacts further than PAD_HALF_LENGTH - 2 mm from the TCP."""
    pose = clear_of_table(grasp.detach().numpy(), float(width[0]), float(points[0, :, 2].amin()), clearance)
    if pose is None:
        return None
    approach = pose[:3, 2]
    depth = float(((contacts.detach().numpy() - pose[:3, 3]) @ approach).max())  # of the lower contact, below the TCP
    for back in np.arange(0.0, max(PAD_HALF_LENGTH - 0.002 - depth, 0.0) + 1e-9, RAISE_STEP):
        higher = torch.as_tensor(pose, dtype=grasp.dtype).clone()
        higher[:3, 3] -= torch.as_tensor(approach * back, dtype=grasp.dtype)
        if not _grasp_collides(mesh, samples, pads, points, higher[None], width)[0]:
            return higher
    return None


def _nearby_grasp(points: torch.Tensor, faces: torch.Tensor, mapped: torch.Tensor, clearance: float):
    """The best antipodal grasp on the variant within ADJUST_RADIUS of the mapped one, or None."""
    surface = trimesh.Trimesh(points.numpy(), faces.numpy(), process=False)
    mapped = mapped.numpy()
    for g in antipodal_grasps(surface, table_height=float(points[:, 2].min()), samples=3000, candidates=80,
                              near=(mapped[:3, 3], ADJUST_RADIUS), clearance=clearance):
        if np.linalg.norm(g.pose[:3, 3] - mapped[:3, 3]) < ADJUST_RADIUS \
                and abs(g.pose[:3, 1] @ mapped[:3, 1]) > np.cos(np.radians(30)):
            return g if g.pose[:3, 1] @ mapped[:3, 1] > 0 else half_turn(g)
    return None


def check_collisions(demo: Demo, mesh: Mesh, vertices: torch.Tensor, out: Transfer) -> torch.Tensor:
    """(B, T) the hand meets the variant or the table.

    Approach, descent and retreat test the palm (a box) and both fingers (their collision meshes)
    against the variant's surface; while
    the hand holds the object only the palm is tested, at the grasp (the pads touch the object by
    design, and when releasing they open away from it). Every step tests the boxes against the table.
    """
    fid, bary = out.samples if out.samples is not None else surface_samples(mesh, SAMPLES)
    surface = map_points(_metric(mesh, vertices.detach(), demo), mesh.faces, fid, bary)
    tcp = out.tcp_poses.detach()
    in_object = se3.inverse(out.object_poses.detach()) @ tcp  # (B, T, 4, 4)
    open_hand = torch.tensor([PHASES[p][0] in OPEN_PHASES for p in demo.phase])
    # Fingers closing on the object stop at its surface: that is contact, not collision.
    opening = torch.maximum(2 * out.fingers.detach(), out.width.detach()[:, None] + 2 * CONTACT_GAP)
    boxes = torch.as_tensor(hand_boxes(opening.numpy()))  # (B, T, 3, 3, 2)
    B, T = out.fingers.shape
    collision = torch.zeros(B, T, dtype=torch.bool)
    steps = torch.nonzero(open_hand)[:, 0]
    held = torch.tensor([demo.phases.closed])
    for b in range(B):
        for idx, fingers in ((steps, True), (held, False)):
            rel = in_object[b, idx]
            local = (surface[b][None] - rel[:, None, :3, 3]) @ rel[:, :3, :3]
            hit = points_in_boxes(local, boxes[b, idx][:, :1], CONTACT_GAP / 2)  # the palm
            if fingers:  # the fingers as their collision meshes
                hit |= points_in_fingers(local, opening[b, idx], CONTACT_GAP / 2)
            collision[b, idx] = hit.any(-1)
    # the table: the hand's and fingers' own collision meshes (the boxes are coarser)
    hand = hand_points(opening)  # (B, T, P, 3)
    lowest = (hand @ tcp[..., :3, :3].transpose(-1, -2) + tcp[..., None, :3, 3])[..., 2].amin(-1)
    return collision | (lowest < 0.0)


def solve_joints(demo: Demo, out: Transfer, panda: Panda | None = None, *, device="cpu") -> PathResult:
    """Joint paths for the transferred TCP poses, seeded with the source demo's joints.

    The IK runs on `panda`'s device (default: the Panda chain on `device`, see `slipdiff.devices`);
    the paths come back on the device of the TCP poses."""
    panda = panda or load_panda(device=resolve_device(device))
    B = out.tcp_poses.shape[0]
    seeds = torch.as_tensor(demo.targets[0], dtype=panda.dtype, device=panda.device)[None].expand(B, -1, -1)
    path = solve_path(panda, out.tcp_poses.to(panda.device, panda.dtype), seeds=seeds)
    home = out.tcp_poses.device
    out.joints = PathResult(*(getattr(path, f.name).to(home) for f in fields(PathResult)))
    return out.joints
