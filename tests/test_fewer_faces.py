"""Fewer faces for pictures and cameras: fewer triangles over the same vertices, the same surface."""

import numpy as np
import trimesh

from slipdiff.objects import load_builtin
from slipdiff.mesh import fewer_faces


def test_fewer_faces_draw_the_same_closed_surface_with_at_most_the_limit():
    mesh = load_builtin("mug")  # 19,720 faces
    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy()
    small = fewer_faces(vertices, faces, limit=4000)
    assert 3900 <= len(small) <= 4000
    assert small.min() >= 0 and small.max() < len(vertices)  # indices into the input's vertices
    full, drawn = trimesh.Trimesh(vertices, faces, process=False), trimesh.Trimesh(vertices, small, process=False)
    assert drawn.is_watertight
    assert abs(drawn.area / full.area - 1) < 0.005
    points, _ = trimesh.sample.sample_surface(drawn, 2000, seed=0)
    off = np.abs(trimesh.proximity.signed_distance(full, points))
    assert off.max() < 0.01 * np.ptp(vertices, axis=0).max()  # within 1 % of the mug's size


def test_a_mesh_within_the_limit_is_drawn_as_it_is():
    mesh = load_builtin("hex_nut")  # 3,036 faces
    assert np.array_equal(fewer_faces(mesh.vertices.numpy(), mesh.faces.numpy(), limit=4000), mesh.faces.numpy())


def test_fewer_faces_are_computed_once_per_mesh_and_limit(tmp_path, monkeypatch):
    from slipdiff import mesh as mesh_module

    monkeypatch.setenv("SLIPDIFF_CACHE", str(tmp_path))
    calls, collapse = [], mesh_module._collapse_edges
    monkeypatch.setattr(mesh_module, "_collapse_edges", lambda v, f, limit: calls.append(limit) or collapse(v, f, limit))
    mesh = load_builtin("plate")  # 7,872 faces
    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy()
    first = fewer_faces(vertices, faces, limit=4000)
    assert np.array_equal(fewer_faces(vertices.copy(), faces.copy(), limit=4000), first) and calls == [4000]
    assert len(fewer_faces(vertices, faces, limit=2000)) <= 2000 and calls == [4000, 2000]
    assert np.array_equal(first, collapse(np.ascontiguousarray(vertices), np.ascontiguousarray(faces, np.int64), 4000))
