"""Convex collision parts of an object for MuJoCo (which collides every mesh as its convex hull).

coacd decomposes the object once; the parts are cached on disk by a hash of the geometry and the
settings, so the set-up pays for it once per object (8-20 s for a built-in on 2 cores).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..atomic import write_npz

# Concavity threshold and part budget: a mug's inside and handle, a bracket's corner stay open.
THRESHOLD = 0.04
MAX_PARTS = 32


def cache_dir() -> Path:
    """Where decompositions are kept: $SLIPDIFF_CACHE or ~/.cache/slipdiff."""
    return Path(os.environ.get("SLIPDIFF_CACHE", Path.home() / ".cache" / "slipdiff"))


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


def carry_parts(parts: list[tuple[np.ndarray, np.ndarray]], canonical: np.ndarray, faces: np.ndarray,
                variant: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The canonical mesh's convex parts moved onto a variant through the correspondence.

    Each part vertex is written as its closest point on the canonical surface (face, barycentric) plus
    an offset along that face's normal; on the variant the same face and weights give the new point
    and the variant's face normal carries the offset. MuJoCo takes each part's convex hull again.
    """
    import igl

    def normals(v):
        n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-18)

    n0, n1 = normals(canonical), normals(variant)
    out = []
    for v, f in parts:
        _, face, closest = igl.point_mesh_squared_distance(v, canonical, faces)
        a, b, c = (canonical[faces[face, k]] for k in range(3))
        bary = _barycentric(closest, a, b, c)
        offset = ((v - closest) * n0[face]).sum(1, keepdims=True)
        moved = sum(bary[:, k:k + 1] * variant[faces[face, k]] for k in range(3)) + offset * n1[face]
        out.append((moved, f))
    return out


def _barycentric(p, a, b, c) -> np.ndarray:
    """Barycentric coordinates (P, 3) of points p in triangles (a, b, c)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    return np.stack([1 - v - w, v, w], 1)
