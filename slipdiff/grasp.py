"""Antipodal top-down grasps for the Franka hand, and the hand's shape for collision checks.

A grasp is two contact points on the object's surface whose normals face each other along a
horizontal closing axis, narrow enough for the fingers (opening <= 8 cm with a margin) and high enough
that the fingertips clear the table. The hand and fingers are boxes in the TCP frame (z: approach,
y: closing); a grasp or a hand pose is collision-free when no point sampled on the object lies inside
a box (the object's surface points are tested, which needs no signed distance).
"""

from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from .correspondence import sample_evenly
from .robot import MAX_OPENING, PAD_HALF_LENGTH, PAD_HALF_WIDTH

# Franka hand in the TCP frame, from the collision meshes that ship with the URDF (m).
FINGER_JOINT_Z = 0.0584  # finger joints below the hand (URDF)
TCP_Z = 0.105  # the TCP below the hand (URDF's panda_grasptarget)
FINGER_LENGTH = 0.054  # finger from its joint to the tip; the tip is 7 mm beyond the TCP
FINGER_TIP = 0.0072
FINGER_THICKNESS = 0.0264  # along y, outward from the inner pad face
FINGER_HALF_WIDTH = 0.0105
HAND_BOTTOM = -0.039  # the palm, above the TCP
HAND_BOX = ((-0.032, 0.032), (-0.104, 0.104), (-0.131, HAND_BOTTOM))
OPENING_MARGIN = 0.01  # extra opening before closing, m
TABLE_CLEARANCE = 0.004  # fingertips stay this far above the table, m
# ... or this far, for a part too thin to be held with TABLE_CLEARANCE (a 5.5 mm gear: the pads would
# hold its top 1.5 mm); `demo.record_demo` tries it where no grasp held with TABLE_CLEARANCE.
THIN_PART_CLEARANCE = 0.002
MAX_NORMAL_ANGLE = np.radians(15)  # between a contact normal and the closing axis
CLOSING_TURN = np.radians(10)  # closing directions turned from straight in, for faces that are not parallel
LEVEL_SLOPE = np.sin(np.radians(1))  # a side sloping more than this is also closed on horizontally
GRASP_SAMPLES = 6000  # surface points a grasp is searched and its pads checked on (`pad_misses` needs them this dense)
COLLISION_STRIDE = 3  # every third surface sample is enough to find the hand inside the object
MAX_TILT = np.radians(40)  # of the closing axis from horizontal (a plate's sloped rim)
_CLOSING_TURNS = [trimesh.transformations.rotation_matrix(a, [0, 0, 1])[:3, :3] for a in (CLOSING_TURN, -CLOSING_TURN)]
# why a contact or a pair of contacts tried by the grasp search is no grasp
REJECTIONS = {
    "in_front": "other material in front of the pad at the contact",
    "no_opposite": "no surface opposite the contact",
    "too_wide": "wider than the hand opens",
    "outside_cone": f"a normal over {np.degrees(MAX_NORMAL_ANGLE):.0f} degrees from the closing axis",
    "too_low": "too low for the fingertips to clear the table",
    "hand_collides": "the hand runs into the object on its way down",
    "pad_off_surface": "a pad on an edge or a tip",
}


@dataclass
class Grasp:
    """A grasp in the object's frame (metres): TCP pose, opening, and the two contacts."""

    pose: np.ndarray  # (4, 4) TCP in the object frame
    width: float  # distance between the contacts
    contacts: np.ndarray  # (2, 3) left (+y) and right (-y) finger contacts
    faces: np.ndarray  # (2,) face ids of the contacts
    barycentric: np.ndarray  # (2, 3)
    normal_angle: float  # worst angle between a contact normal and the closing axis (rad)
    score: float


def opening_for(width: float) -> float:
    """How far the fingers open around an object `width` wide before they close on it (and after they let go)."""
    return min(MAX_OPENING, width + OPENING_MARGIN)


def hand_boxes(opening, sweep: float = 0.0) -> np.ndarray:
    """(..., 3, 3, 2) boxes (hand, +y finger, -y finger) in the TCP frame: [box][axis] = (lo, hi).

    opening: pad-to-pad distance, a number or an array of them. sweep: extend the boxes backwards
    along the approach (the volume swept while descending).
    """
    half = np.asarray(opening, dtype=np.float64) / 2
    boxes = np.zeros(half.shape + (3, 3, 2))
    boxes[..., 0, :, :] = [HAND_BOX[0], HAND_BOX[1], (HAND_BOX[2][0] - sweep, HAND_BOX[2][1])]
    for k, sign in ((1, 1.0), (2, -1.0)):
        boxes[..., k, 0, :] = (-FINGER_HALF_WIDTH, FINGER_HALF_WIDTH)
        inner, outer = sign * half, sign * (half + FINGER_THICKNESS)
        boxes[..., k, 1, 0], boxes[..., k, 1, 1] = np.minimum(inner, outer), np.maximum(inner, outer)
        boxes[..., k, 2, :] = (FINGER_TIP - FINGER_LENGTH - sweep, FINGER_TIP)
    return boxes


def points_in_boxes(points, boxes, margin: float = 0.0):
    """(..., P) bool: points (..., P, 3) in the TCP frame inside any box (..., K, 3, 2) grown by `margin`.

    Works on numpy arrays and on torch tensors alike.
    """
    lo, hi = boxes[..., None, :, :, 0] - margin, boxes[..., None, :, :, 1] + margin
    inside = (points[..., :, None, :] > lo) & (points[..., :, None, :] < hi)
    return inside.all(-1).any(-1)


def hand_collides(surface: np.ndarray, tcp_in_object: np.ndarray, opening: float, sweep: float = 0.0,
                  margin: float = 0.001) -> bool:
    """Whether the hand at `tcp_in_object` (4, 4) with `opening` has object surface points inside it."""
    local = (surface - tcp_in_object[:3, 3]) @ tcp_in_object[:3, :3]
    return bool(points_in_boxes(local, hand_boxes(opening, sweep), margin).any())


def box_corners(boxes):
    """(..., K * 8, 3) corners of boxes (..., K, 3, 2) (numpy or torch)."""
    idx = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    stack = np.stack if isinstance(boxes, np.ndarray) else torch.stack
    corners = [stack([boxes[..., 0, i], boxes[..., 1, j], boxes[..., 2, k]], -1) for i, j, k in idx]
    return stack(corners, -2).reshape(*boxes.shape[:-3], -1, 3)


@functools.cache
def _mesh_points(part: str) -> np.ndarray:
    """Vertices of the Franka 'finger' or 'hand' collision mesh (the URDF's), in that link's frame."""
    from .robot import collision_mesh_path

    return np.asarray(trimesh.load(collision_mesh_path(part), force="mesh").vertices, dtype=np.float64)


@functools.cache
def _finger_halfspaces() -> tuple[np.ndarray, np.ndarray]:
    """The finger's convex collision mesh as half-spaces n . x <= d in the finger's frame."""
    hull = trimesh.convex.convex_hull(_mesh_points("finger"))
    normals = hull.face_normals
    offsets = (normals * hull.triangles[:, 0]).sum(1)
    planes = np.unique(np.round(np.c_[normals, offsets], 6), axis=0)
    return planes[:, :3], planes[:, 3]


def points_in_fingers(points: torch.Tensor, opening: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """(..., P) bool: points (..., P, 3) in the TCP frame inside either finger (its collision mesh,
    grown by `margin`) at `opening` (...)."""
    n, d = (torch.as_tensor(x, dtype=points.dtype) for x in _finger_halfspaces())
    corners = torch.as_tensor(_mesh_points("finger"), dtype=points.dtype)
    lo, hi = corners.amin(0) - margin, corners.amax(0) + margin
    half = opening[..., None] / 2
    zero = torch.zeros_like(half)
    out = torch.zeros(points.shape[:-1], dtype=torch.bool)
    for sign in (1.0, -1.0):
        origin = torch.stack([zero, sign * half, zero + FINGER_JOINT_Z - TCP_Z], -1)  # (..., 1, 3)
        local = (points - origin) * points.new_tensor([sign, sign, 1.0])  # the -y finger is turned about z
        near = ((local >= lo) & (local <= hi)).all(-1)  # the finger's box first: most points are far
        out[near] |= ((local[near] @ n.T) <= d + margin).all(-1)
    return out


def finger_points(opening):
    """(..., 2 P, 3) both fingers' collision-mesh vertices in the TCP frame at `opening` (numpy or torch).

    The fingers sit FINGER_JOINT_Z below the hand and the TCP TCP_Z below it; the -y finger is the +y
    one turned half a turn about z, as in the URDF.
    """
    v = _mesh_points("finger")
    is_torch = isinstance(opening, torch.Tensor)
    half = (opening.detach().cpu().numpy() if is_torch else np.asarray(opening, dtype=np.float64))[..., None, None] / 2
    shift = np.concatenate([np.zeros_like(half), half, np.zeros_like(half)], -1)
    offset = np.array([0.0, 0.0, FINGER_JOINT_Z - TCP_Z])
    points = np.concatenate([v + shift + offset, v * [-1.0, -1.0, 1.0] - shift + offset], -2)
    return torch.as_tensor(points, dtype=opening.dtype) if is_torch else points


def hand_points(opening):
    """(..., P, 3) vertices of the hand's and both fingers' collision meshes in the TCP frame."""
    fingers = finger_points(opening)
    hand = _mesh_points("hand") - [0.0, 0.0, TCP_Z]
    if isinstance(fingers, torch.Tensor):
        hand = torch.as_tensor(hand, dtype=fingers.dtype).expand(*fingers.shape[:-2], -1, 3)
        return torch.cat([hand, fingers], -2)
    return np.concatenate([np.broadcast_to(hand, fingers.shape[:-2] + hand.shape), fingers], -2)


def lowest_hand_point(tcp_in_world: np.ndarray, opening: float) -> float:
    """World height of the lowest point of the hand and fingers (their collision meshes) at a TCP pose."""
    pts = hand_points(opening)
    return float((pts @ tcp_in_world[:3, :3].T + tcp_in_world[:3, 3])[:, 2].min())


def clear_of_table(pose: np.ndarray, width: float, table_height: float,
                   clearance: float = TABLE_CLEARANCE) -> np.ndarray | None:
    """The grasp `pose` moved back along its approach until the open hand (its lowest state: on a tilted
    hand closing lifts the lower finger) is `clearance` above the table, the pads reaching down over
    low contacts; None when the contacts would end up more than PAD_HALF_LENGTH - 2 mm from the TCP."""
    deficit = table_height + clearance - lowest_hand_point(pose, opening_for(width))
    if deficit <= 0:
        return pose
    rise = -pose[2, 2]  # height gained per metre back along the approach
    if rise <= 0.1 or deficit / rise > PAD_HALF_LENGTH - 0.002:
        return None
    out = pose.copy()
    out[:3, 3] -= pose[:3, 2] * deficit / rise
    return out


def half_turn(grasp: Grasp) -> Grasp:
    """The same grasp turned half a turn about the approach axis (the fingers swap contacts)."""
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    return Grasp(grasp.pose @ flip, grasp.width, grasp.contacts[::-1].copy(), grasp.faces[::-1].copy(),
                 grasp.barycentric[::-1].copy(), grasp.normal_angle, grasp.score)


def _tcp_frame(centre: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """TCP pose with y along `closing` and z (the approach) as close to straight down as allowed."""
    y = closing / np.linalg.norm(closing)
    down = np.array([0.0, 0.0, -1.0])
    z = down - y * (down @ y)
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = centre
    return T


def surface_samples(mesh: trimesh.Trimesh, count: int, seed: int = 0):
    """Evenly spread surface points, their face ids and face normals."""
    points, faces = sample_evenly(mesh, count, seed)
    if len(points) < count // 2:  # sample_surface_even can return few points on thin meshes
        points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points), np.asarray(faces), mesh.face_normals[faces]


def antipodal_grasps(mesh: trimesh.Trimesh, *, table_height: float = 0.0, samples: int = GRASP_SAMPLES,
                     candidates: int = 600, seed: int = 0, max_width: float = MAX_OPENING - OPENING_MARGIN,
                     approach: float = 0.1, near: tuple[np.ndarray, float] | None = None,
                     rejected: Counter | None = None, clearance: float = TABLE_CLEARANCE) -> list[Grasp]:
    """Collision-free antipodal grasps on `mesh` (object frame, metres, resting on z = table_height), best first.

    Each candidate contact p (normal n, near horizontal) is paired with the first surface point q
    behind it along -n, and along -n turned CLOSING_TURN about the vertical either way (each levelled
    too where the side slopes by less than the cone: `_closing_directions`); the pair is
    kept when both normals lie within MAX_NORMAL_ANGLE of the closing axis p -> q, the width fits the
    hand, the fingertips clear the table by `clearance`, and neither the grasp nor the descent along
    `approach` metres puts the hand into the object. Score: normal misalignment plus the horizontal
    distance of the grasp centre from the object's centre of mass and the tilt (lower is better).
    near: (point, radius) to look only for contacts within radius of a point (a grasp to replace).
    rejected: a Counter that gets why each contact or pair tried was not a grasp (REJECTIONS).
    """
    points, faces, normals = surface_samples(mesh, samples, seed)
    com = mesh.center_mass if mesh.is_volume else points.mean(0)
    rng = np.random.default_rng(seed)
    horizontal = np.abs(normals[:, 2]) < np.sin(MAX_TILT)
    if near is not None:
        horizontal &= np.linalg.norm(points - near[0], axis=1) < near[1]
    starts = rng.permutation(np.flatnonzero(horizontal))[:candidates]
    grasps, rejected = [], Counter() if rejected is None else rejected
    for i in starts:
        found = [_opposite_contacts(points, closing, i) for closing in _closing_directions(normals[i])]
        pairs = set().union(*(f for f in found if not isinstance(f, str)))
        if not pairs:  # material in front only if it was so along every closing direction
            rejected["in_front" if all(f == "in_front" for f in found) else "no_opposite"] += 1
        for j in pairs:
            grasp = _grasp(mesh, points, faces, normals, i, j, com, table_height, max_width, approach, clearance)
            if isinstance(grasp, Grasp):
                grasps.append(grasp)
            else:
                rejected[grasp] += 1
    grasps.sort(key=lambda g: g.score)
    return grasps


def _closing_directions(normal: np.ndarray) -> list[np.ndarray]:
    """Directions to close along from a contact: straight in (-normal), and turned about the vertical
    by CLOSING_TURN either way, so that two faces up to twice that from parallel (a tapered part) are
    each met within its cone; for a side that slopes by less than the cone (a drafted edge), each of
    them levelled too, which meets the opposite side at the same height rather than lower down (on
    a flat part, too near the table for the fingertips)."""
    straight = [-normal] + [-(turn @ normal) for turn in _CLOSING_TURNS]
    if not LEVEL_SLOPE < abs(normal[2]) < np.sin(MAX_NORMAL_ANGLE):
        return straight
    level = [d * [1.0, 1.0, 0.0] for d in straight]
    return straight + [d / np.linalg.norm(d) for d in level]


def _opposite_contacts(points: np.ndarray, closing: np.ndarray, i: int) -> set[int] | str:
    """Where the other finger meets the object when closing from p = points[i] along `closing`, or why
    nowhere (a REJECTIONS key).

    Two answers: the first surface behind p (a wall held from both sides, one finger in a cavity) and
    the outermost point on the line (the whole object between the fingers); p itself must be the
    outermost material in front of the pad.
    """
    p = points[i]
    rel = points - p
    t = rel @ closing  # depth behind p along the closing direction
    off_line = np.linalg.norm(rel - t[:, None] * closing, axis=1)
    if np.any((t < -1e-3) & (off_line < PAD_HALF_WIDTH)):
        return "in_front"  # the pad would touch that first
    ahead = np.flatnonzero((t > 1e-3) & (off_line < 1.5e-3))
    if ahead.size == 0:
        return "no_opposite"
    return {int(ahead[np.argmin(t[ahead])]), int(ahead[np.argmax(t[ahead])])}


def _grasp(mesh, points, faces, normals, i, j, com, table_height, max_width, approach, clearance) -> Grasp | str:
    """The grasp with contacts i (+y finger) and j (-y finger), or why there is none (a REJECTIONS key)."""
    p, q, n = points[i], points[j], normals[i]
    closing = q - p
    width = float(np.linalg.norm(closing))
    if width > max_width:
        return "too_wide"
    axis = closing / width
    angle = max(np.arccos(np.clip(-n @ axis, -1, 1)), np.arccos(np.clip(normals[j] @ axis, -1, 1)))
    if angle > MAX_NORMAL_ANGLE:  # each contact's own cone, not the two normals' angle (a tapered part)
        return "outside_cone"
    centre = (p + q) / 2
    pose = clear_of_table(_tcp_frame(centre, -closing), width, table_height, clearance)
    if pose is None:
        return "too_low"
    opening = opening_for(width)
    if hand_collides(points[::COLLISION_STRIDE], pose, opening, sweep=approach):
        return "hand_collides"
    if pad_misses(points, pose, width):
        return "pad_off_surface"
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[[faces[i], faces[j]]], np.stack([p, q]))
    tilt = np.degrees(np.arcsin(min(1.0, abs(axis[2]))))
    score = np.degrees(angle) + 0.2 * tilt + 100 * np.linalg.norm((centre - com)[:2])
    return Grasp(pose, width, np.stack([p, q]), np.array([faces[i], faces[j]]), bary, float(angle), float(score))


def pad_misses(points: np.ndarray, pose: np.ndarray, width: float) -> bool:
    """Whether a pad would sit on an edge or a tip: each pad's quadrants need object surface under them.

    The two quadrants towards the palm are required only where the object rises above the TCP
    (a flat part lower than the pad, a thin gear, is held by the fingertip half of the pads).
    """
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    on_pad = (np.abs(local[:, 0]) < PAD_HALF_WIDTH) & (np.abs(local[:, 2]) < PAD_HALF_LENGTH)
    rises = bool(((np.abs(local[:, 0]) < PAD_HALF_WIDTH) & (np.abs(local[:, 1]) < width / 2 + 2e-3)
                  & (local[:, 2] < -2e-3)).any())
    needed = 4 if rises else 2
    for side in (1.0, -1.0):
        touching = on_pad & (np.abs(side * local[:, 1] - width / 2) < 2e-3)
        quadrants = {(bool(x > 0), bool(z > 0)) for x, z in local[touching][:, [0, 2]]}
        if len(quadrants if rises else {q for q in quadrants if q[1]}) < needed:
            return True
    return False
