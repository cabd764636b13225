"""Convex collision parts of an object for MuJoCo (which collides every mesh as its convex hull).

coacd decomposes the object once; the parts are cached on disk by a hash of the geometry and the
settings, so the set-up pays for it once per object (8-20 s for a built-in on 2 cores). A variant's
parts are the canonical ones carried through the correspondence (`embed_parts`, once per object, then
`PartEmbedding.carry` per variant), so no decomposition runs per variant.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from ..atomic import write_npz
from ..cache import cache_dir

# Concavity threshold and part budget: a mug's inside and handle, a bracket's corner stay open.
THRESHOLD = 0.04
MAX_PARTS = 32


def convex_parts(vertices: np.ndarray, faces: np.ndarray, *, threshold: float = THRESHOLD,
                 max_parts: int = MAX_PARTS, seed: int = 0, cache: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """Approximately convex parts (vertices, faces) covering the closed mesh (coacd, cached unless cache=False)."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    key = hashlib.sha256(vertices.round(9).tobytes() + faces.tobytes()
                         + f"{threshold}-{max_parts}-{seed}".encode()).hexdigest()[:24]
    path = cache_dir() / "coacd" / f"{key}.npz"
    if cache and path.exists():
        with np.load(path) as data:
            count = int(data["count"])
            return [(data[f"v{i}"], data[f"f{i}"]) for i in range(count)]
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), threshold=threshold, max_convex_hull=max_parts,
                            preprocess_resolution=30, resolution=1000, seed=seed)
    parts = [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]
    if not cache:
        return parts
    arrays = {"count": np.array(len(parts))}
    for i, (v, f) in enumerate(parts):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    write_npz(path, **arrays)
    return parts


@dataclass(frozen=True)
class PartEmbedding:
    """An object's convex parts written on its surface, once per object, so that carrying them onto a
    variant through the correspondence is a gather (`carry`).

    Each part vertex is its closest point on the canonical surface (face, barycentric weights) plus an
    offset in that face's frame (along its first edge, across it, along its normal: a vertex whose
    closest point is on an edge or a corner lies off the normal); on a variant the same face and
    weights give the new point and the variant's face frame carries the offset. MuJoCo takes each
    part's convex hull again.
    """

    mesh_faces: np.ndarray  # (F, 3) of the canonical mesh, and so of every variant
    part_faces: tuple  # each part's faces (into its own vertices)
    sizes: tuple  # each part's vertex count
    face: np.ndarray  # (P,) the closest face of every part vertex, all parts in a row
    bary: np.ndarray  # (P, 3) barycentric weights of the closest point on that face
    offset: np.ndarray  # (P, 3) from the closest point, in the face's frame (`_face_frames`)

    def carry(self, variant: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """The parts (vertices, faces) on a variant (V, 3), vertex i of which corresponds to the
        canonical mesh's vertex i."""
        corners = variant[self.mesh_faces[self.face]]  # (P, 3, 3): only the faces the parts sit on
        moved = (self.bary[:, :, None] * corners).sum(1) + np.einsum("pk,pkj->pj", self.offset, _face_frames(corners))
        return list(zip(np.split(moved, np.cumsum(self.sizes)[:-1]), self.part_faces))


def embed_parts(parts: list[tuple[np.ndarray, np.ndarray]], canonical: np.ndarray, faces: np.ndarray) -> PartEmbedding:
    """The `PartEmbedding` of `parts` (vertices, faces) on the canonical mesh (canonical (V, 3), faces (F, 3))."""
    import igl

    faces = np.ascontiguousarray(faces, dtype=np.int64)
    points = np.concatenate([v for v, _ in parts])
    _, face, closest = igl.point_mesh_squared_distance(points, canonical, faces)  # one AABB tree for all
    corners = canonical[faces[face]]  # (P, 3, 3)
    offset = np.einsum("pj,pkj->pk", points - closest, _face_frames(corners))
    return PartEmbedding(faces, tuple(f for _, f in parts), tuple(len(v) for v, _ in parts), face,
                         _barycentric(closest, *corners.transpose(1, 0, 2)), offset)


def _face_frames(corners: np.ndarray) -> np.ndarray:
    """(P, 3, 3) orthonormal frames of triangles given by their corners (P, 3, 3): rows along the
    first edge, across it in the triangle's plane, and along the unit normal."""
    unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-18)  # noqa: E731
    along = unit(corners[:, 1] - corners[:, 0])
    normal = unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
    return np.stack([along, np.cross(normal, along), normal], 1)


def _barycentric(p, a, b, c) -> np.ndarray:
    """Barycentric coordinates (P, 3) of points p in triangles (a, b, c)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    return np.stack([1 - v - w, v, w], 1)
