"""Triangles out of a binary Open Inventor 2.1 file that holds one `IndexedTriangleStripSet`.

SGI's demo models (Debian's `inventor-data`: the machine shop's gears) come in this form; no
maintained Python package reads it, and trimesh does not. This reads just that form: the strip set's
`VertexProperty` vertices and its `coordIndex` strips (big-endian, as the format stores them), and
refuses any other file, or one with transforms that would place the shape elsewhere.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .errors import MeshError

HEADER = b"#Inventor V2.1 binary"
# nodes that would move, scale or add geometry: a file with any of them is not the simple form read here
UNSUPPORTED = (b"Transform", b"Translation", b"Rotation", b"Scale", b"Matrix", b"Coordinate3", b"IndexedFaceSet")


def _field(data: bytes, name: bytes, dtype: str, width: int, path: Path) -> np.ndarray:
    """The values of the one multiple-value field `name`: its name (length-prefixed, padded to 4
    bytes), then a count and that many records of `width` values."""
    tag = struct.pack(">i", len(name)) + name + b"\0" * (-len(name) % 4)
    if data.count(tag) != 1:
        raise MeshError(f"{path}: expected one {name.decode()} field in the Inventor file, found {data.count(tag)}")
    start = data.index(tag) + len(tag)
    (count,) = struct.unpack(">i", data[start:start + 4])
    size = np.dtype(dtype).itemsize * width * count
    if count <= 0 or start + 4 + size > len(data):
        raise MeshError(f"{path}: the {name.decode()} field is truncated")
    return np.frombuffer(data[start + 4:start + 4 + size], dtype=dtype).reshape(count, width)


def read_triangle_strips(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and faces (F, 3) of the file's triangle strips, in its own units. Each strip
    (indices up to a -1) gives triangles (s0 s1 s2), (s2 s1 s3), ...: every other one flipped, so all
    keep the strip's winding; repeated indices give no triangle."""
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(HEADER):
        raise MeshError(f"{path}: not a binary Open Inventor 2.1 file")
    if data.count(b"IndexedTriangleStripSet") != 1 or any(node in data for node in UNSUPPORTED):
        raise MeshError(f"{path}: only a file with one IndexedTriangleStripSet and no transforms can be read")
    vertices = _field(data, b"vertex", ">f4", 3, path).astype(np.float64)
    index = _field(data, b"coordIndex", ">i4", 1, path)[:, 0]
    if index.max() >= len(vertices) or index.min() < -1:
        raise MeshError(f"{path}: the strips index vertices that do not exist")
    faces = []
    for strip in np.split(index, np.flatnonzero(index == -1)):
        strip = strip[strip >= 0]
        for k in range(len(strip) - 2):
            a, b, c = strip[k:k + 3]
            faces.append((a, b, c) if k % 2 == 0 else (b, a, c))
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return vertices, faces[distinct]
