"""Binary Open Inventor triangle strips (`slipdiff.inventor`): SGI's gears are fetched through it."""

import struct

import numpy as np
import pytest
import trimesh

from slipdiff.errors import MeshError
from slipdiff.inventor import HEADER, read_triangle_strips


def _tag(name: bytes) -> bytes:
    return struct.pack(">i", len(name)) + name + b"\0" * (-len(name) % 4)


def _inventor(vertices, index, extra: bytes = b"") -> bytes:
    """A file in the form SGI's models have: a strip set with its vertices in a VertexProperty."""
    v = np.asarray(vertices, dtype=">f4")
    i = np.asarray(index, dtype=">i4")
    return (HEADER + b"\n" + _tag(b"Separator") + extra + _tag(b"IndexedTriangleStripSet") + _tag(b"VertexProperty")
            + _tag(b"vertex") + struct.pack(">i", len(v)) + v.tobytes()
            + _tag(b"coordIndex") + struct.pack(">i", len(i)) + i.tobytes())


TETRA = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]


def test_strips_become_a_closed_surface_wound_one_way(tmp_path):
    """One strip around a tetrahedron, a second strip of one repeated index (no triangle): four faces,
    each edge shared by two of them in opposite directions (every other strip triangle is flipped)."""
    path = tmp_path / "tetra.iv"
    path.write_bytes(_inventor(TETRA, [1, 0, 2, 3, 1, 0, -1, 2, 2, 3, -1]))
    vertices, faces = read_triangle_strips(path)
    assert np.allclose(vertices, TETRA) and faces.shape == (4, 3)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert abs(mesh.volume) == pytest.approx(1 / 6)


@pytest.mark.parametrize(("content", "says"), [
    (b"solid ascii stl\n", "not a binary Open Inventor"),
    (_inventor(TETRA, [1, 0, 2, 3], extra=_tag(b"Transform")), "no transforms"),
    (_inventor(TETRA, [1, 0, 2, 7]), "do not exist"),
    (_inventor(TETRA, [1, 0, 2, 3])[:-8], "truncated"),
])
def test_other_inventor_files_are_refused_with_the_reason(tmp_path, content, says):
    path = tmp_path / "other.iv"
    path.write_bytes(content)
    with pytest.raises(MeshError, match=says):
        read_triangle_strips(path)
