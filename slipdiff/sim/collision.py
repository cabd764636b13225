"""Convex collision parts of an object for MuJoCo (which collides every mesh as its convex hull).

coacd decomposes the object once; the parts are cached on disk by a hash of the geometry and the
settings, so the set-up pays for it once per object (8-20 s for a built-in on 2 cores).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

# Concavity threshold and part budget: a mug's inside and handle, a bracket's corner stay open.
THRESHOLD = 0.04
MAX_PARTS = 32


def cache_dir() -> Path:
    """Where decompositions are kept: $SLIPDIFF_CACHE or ~/.cache/slipdiff."""
    return Path(os.environ.get("SLIPDIFF_CACHE", Path.home() / ".cache" / "slipdiff"))


def convex_parts(vertices: np.ndarray, faces: np.ndarray, *, threshold: float = THRESHOLD,
                 max_parts: int = MAX_PARTS, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Approximately convex parts (vertices, faces) covering the closed mesh (coacd, cached)."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    key = hashlib.sha256(vertices.round(9).tobytes() + faces.tobytes()
                         + f"{threshold}-{max_parts}-{seed}".encode()).hexdigest()[:24]
    path = cache_dir() / "coacd" / f"{key}.npz"
    if path.exists():
        with np.load(path) as data:
            count = int(data["count"])
            return [(data[f"v{i}"], data[f"f{i}"]) for i in range(count)]
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), threshold=threshold, max_convex_hull=max_parts,
                            preprocess_resolution=30, resolution=1000, seed=seed)
    parts = [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"count": np.array(len(parts))}
    for i, (v, f) in enumerate(parts):
        arrays[f"v{i}"], arrays[f"f{i}"] = v, f
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return parts
