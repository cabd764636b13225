"""The dense map Phi between the canonical mesh and a variant: surface points, normals and local frames.

A deformation keeps the connectivity, so a surface point given as (face id, barycentric coordinates)
on the canonical mesh has its image on every variant with the same coordinates. The deformation's
local frame at a point is the barycentric blend of its face's vertex rotations, projected back onto
SO(3). Everything is batched over variants (B) and differentiable in the vertices.
"""

from __future__ import annotations

import logging

import numpy as np
import roma
import torch
import trimesh

from .mesh import face_area_vectors


def map_points(vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor, barycentric: torch.Tensor) -> torch.Tensor:
    """Surface points (B, P, 3) on meshes with `vertices` (B, N, 3) from (P,) face ids and (P, 3) weights."""
    corners = vertices[:, faces[face_ids]]  # (B, P, 3, 3)
    return (corners * barycentric.to(vertices)[None, :, :, None]).sum(2)


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor) -> torch.Tensor:
    """Unit outward normals (B, P, 3) of the faces `face_ids`."""
    n = face_area_vectors(faces[face_ids], vertices)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-18)


def local_frames(rotations: torch.Tensor, faces: torch.Tensor, face_ids: torch.Tensor, barycentric: torch.Tensor) -> torch.Tensor:
    """Rotations (B, P, 3, 3) of the deformation at surface points, from per-vertex frames (B, N, 3, 3)."""
    corners = rotations[:, faces[face_ids]]  # (B, P, 3, 3, 3)
    blend = (corners * barycentric.to(rotations)[None, :, :, None, None]).sum(2)
    return roma.special_procrustes(blend)


def sample_evenly(surface: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's even surface sampling (points, face ids), without its "only got N/M samples!" log
    line: it may return fewer than `count`, which the callers make up for."""
    quiet = logging.getLogger("trimesh.sample")
    level, quiet.level = quiet.level, logging.ERROR
    try:
        return trimesh.sample.sample_surface_even(surface, count, seed=seed)
    finally:
        quiet.setLevel(level)


def surface_samples(mesh, count: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """`count` fixed surface points of a `Mesh`, evenly spread, as (face ids (P,), barycentric (P, 3)):
    carried by Phi, the same points on every variant."""
    surface = mesh.to_trimesh()
    points, faces = sample_evenly(surface, count, seed)
    if len(faces) < count:  # even sampling may fall short: top up at random
        more, more_faces = trimesh.sample.sample_surface(surface, count - len(faces), seed=seed + 1)
        points, faces = np.concatenate([points, more]), np.concatenate([faces, more_faces])
    bary = trimesh.triangles.points_to_barycentric(surface.triangles[faces], points)
    return torch.as_tensor(faces), torch.as_tensor(bary)


def points_in_world(vertices: np.ndarray, faces: np.ndarray, samples: tuple[torch.Tensor, torch.Tensor],
                    poses: np.ndarray) -> np.ndarray:
    """(T, P, 3) float32: the surface samples of a mesh with `vertices` (N, 3) (object frame) placed by
    the object poses (T, 4, 4), frame by frame (what a policy sees of the object)."""
    # copies: arrays from Ray's object store are read-only
    return placed(map_points(torch.tensor(vertices)[None], torch.tensor(faces), *samples)[0].numpy(), poses)


def placed(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(T, P, 3) float32: points (P, 3) of the object frame placed by the object poses (T, 4, 4)."""
    return (np.einsum("tij,pj->tpi", poses[:, :3, :3], points) + poses[:, None, :3, 3]).astype(np.float32)
