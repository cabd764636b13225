import numpy as np
import pytest
import torch
import trimesh

from slipdiff import MeshError, prepare


def _box(extents=(0.04, 0.02, 0.01)):
    return trimesh.creation.box(extents=extents)


def test_normalises_to_unit_box_and_maps_back_to_input_units():
    box = _box()
    box.apply_translation([1.0, 2.0, 3.0])
    mesh = prepare(box, remesh=None)  # as it is: the vertices map back one to one
    lo, hi = mesh.vertices.min(0).values, mesh.vertices.max(0).values
    assert torch.allclose((lo + hi) / 2, torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert float((hi - lo).max()) == pytest.approx(1.0)
    assert mesh.scale == pytest.approx(0.04)
    back = mesh.to_input_units(mesh.vertices).numpy()
    assert np.allclose(np.sort(back, axis=0), np.sort(box.vertices, axis=0))


@pytest.mark.parametrize("ext", [".stl", ".ply", ".off", ".obj", ".glb"])
def test_loads_every_format(tmp_path, ext):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    path = tmp_path / f"ball{ext}"
    sphere.export(path)
    mesh = prepare(path, remesh=None)  # as loaded: no edge split
    assert mesh.watertight
    assert mesh.num_vertices == len(sphere.vertices)
    assert mesh.scale == pytest.approx(0.1, rel=1e-3)
    assert mesh.name == "ball"


def test_obj_split_along_texture_seams_is_merged(tmp_path):
    box = _box()
    # one vertex per face corner, each with its own UV: how textured OBJ exports arrive
    lines = []
    for k, face in enumerate(box.faces):
        for j, v in enumerate(face):
            lines.append("v {} {} {}".format(*box.vertices[v]))
            lines.append(f"vt {(k % 4) / 4 + j * 0.01} {j / 3}")
    lines += [f"f {3 * k + 1}/{3 * k + 1} {3 * k + 2}/{3 * k + 2} {3 * k + 3}/{3 * k + 3}" for k in range(len(box.faces))]
    path = tmp_path / "seams.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = prepare(path, remesh=None)
    assert mesh.watertight and mesh.num_vertices == 8
    assert any("merged" in r for r in mesh.repairs)


def test_repairs_degenerate_duplicate_faces_winding_and_small_holes():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    faces = sphere.faces.copy()
    faces[:10] = faces[:10, ::-1]  # flipped winding
    faces = np.vstack([faces[1:], faces[5:7], [[0, 0, 1]]])  # a hole, duplicates, a degenerate face
    mesh = prepare((sphere.vertices, faces))
    assert mesh.watertight
    assert mesh.to_trimesh().volume > 0
    text = " ".join(mesh.repairs)
    assert "degenerate" in text and "duplicate" in text and "filled 1 holes" in text


def test_a_zero_area_needle_of_a_cad_export_is_split_into_its_neighbour_not_left_as_a_slit():
    box = _box((0.04, 0.02, 0.01))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    a, c, e = (int(x) for x in f[0])  # the face (a, c, e) is split at b into two, beside the needle (a, c, b)
    b = len(v)
    v = np.vstack([v, (v[a] + v[c]) / 2])  # b on the edge a-c: (a, c, b) has no area
    faces = np.vstack([f[1:], [[a, b, e], [b, c, e], [a, c, b]]])
    assert trimesh.Trimesh(v, faces, process=False).is_watertight
    mesh = prepare((v, faces), remesh=None)
    assert mesh.watertight and any("split 1 zero-area" in r for r in mesh.repairs)
    assert mesh.to_trimesh().volume * mesh.scale**3 == pytest.approx(0.04 * 0.02 * 0.01, rel=1e-9)


def test_overlapping_parts_are_joined_and_disjoint_parts_kept():
    a, b = _box((0.04, 0.04, 0.04)), _box((0.04, 0.04, 0.04))
    b.apply_translation([0.02, 0, 0])
    joined = prepare(trimesh.util.concatenate([a, b]))
    assert joined.watertight
    assert joined.to_trimesh().volume * joined.scale**3 == pytest.approx(0.06 * 0.04 * 0.04, rel=1e-6)
    c = _box((0.04, 0.04, 0.04))
    c.apply_translation([0.1, 0, 0])
    apart = prepare(trimesh.util.concatenate([a, c]))
    assert apart.watertight and len(apart.to_trimesh().split()) == 2


def test_real_can_with_lid_and_cracks_prepares(shared_meshes):
    mesh = prepare(shared_meshes / "container_can.stl")
    assert mesh.watertight
    assert mesh.scale == pytest.approx(0.08, rel=1e-3)


def test_decimates_scans_above_the_face_limit():
    scan = trimesh.creation.icosphere(subdivisions=7)  # 328k faces
    assert len(scan.faces) > 300_000
    mesh = prepare(scan)
    assert mesh.num_faces <= 200_000 and mesh.watertight
    assert any("decimated" in r for r in mesh.repairs)
    assert mesh.to_trimesh().volume == pytest.approx(4 / 3 * np.pi * 0.5**3, rel=0.01)


def test_refine_splits_long_edges_without_changing_the_shape():
    box = _box((0.04, 0.04, 0.04))
    mesh = prepare(box, max_edge=0.1)
    edges = mesh.to_trimesh().edges_unique_length
    assert mesh.num_vertices > 200 and edges.max() < 0.2  # from 8 vertices and edges of 1.0
    assert mesh.watertight and mesh.to_trimesh().volume == pytest.approx(1.0)


def _open_cup():
    cup = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    top = cup.face_normals[:, 2] > 0.9
    return trimesh.Trimesh(cup.vertices, cup.faces[~top])


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_bytes(bytes(range(256)) * 40), "not a readable|no triangles"),
        (lambda p: p.write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"), "NaN"),
        (lambda p: p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"), "too large to close|no volume"),
        (lambda p: _open_cup().export(p), "open: a hole"),
    ],
    ids=["empty", "garbage", "nan", "single-triangle", "open-cup"],
)
@pytest.mark.filterwarnings("error::RuntimeWarning")  # the one line is all a user sees, no numpy warning before it
def test_bad_files_raise_a_clear_error(tmp_path, make, message):
    path = tmp_path / "bad.obj"
    make(path)
    with pytest.raises(MeshError, match=message):
        prepare(path)


def test_missing_and_unsupported_paths(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        prepare(tmp_path / "nope.stl")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(MeshError, match="unsupported format"):
        prepare(tmp_path / "x.txt")


def test_non_manifold_edges_are_named():
    a = _box()
    b = _box()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    tm = trimesh.util.concatenate([a, b])
    tm.merge_vertices()
    v, f = tm.vertices, tm.faces
    # a third triangle on an existing edge
    extra = np.array([[f[0][0], f[0][1], len(v)]])
    with pytest.raises(MeshError, match="non-manifold"):
        prepare((np.vstack([v, [[0.5, 0.5, 0.5]]]), np.vstack([f, extra])))


def _aspect(mesh):
    v, f = mesh.vertices, mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    longest = torch.stack([(b - a).norm(dim=1), (c - b).norm(dim=1), (a - c).norm(dim=1)], 1).max(1).values
    return longest ** 2 / torch.linalg.cross(b - a, c - a).norm(dim=1)  # 1.15 for an equilateral triangle


def test_remesh_turns_cad_slivers_into_even_triangles_on_the_same_surface(shared_meshes):
    path = shared_meshes / "bracket_anchor.off"
    plain = prepare(path, max_edge=0.05, remesh=None)
    even = prepare(path, max_edge=0.05, remesh=0.025)
    assert float(_aspect(plain).quantile(0.99)) > 50 and float(_aspect(even).quantile(0.99)) < 5
    assert even.to_trimesh().is_watertight and any("remeshed" in r for r in even.repairs)
    assert even.to_trimesh().volume == pytest.approx(plain.to_trimesh().volume, rel=0.005)
    import igl

    squared, _, _ = igl.point_mesh_squared_distance(even.vertices.numpy(), plain.vertices.numpy(), plain.faces.numpy())
    assert np.sqrt(squared.max()) < 1e-3  # on the input surface (unit box)
    with pytest.raises(MeshError, match="must be > 0"):
        prepare(path, remesh=-1.0)


def test_the_remesh_gives_meshlab_every_option(monkeypatch):
    """MeshLab's remeshing (pymeshlab 2025.7) reads an option left to its default from uninitialised
    memory: the differential's arm came out with 2,774, 2,795 or 2,829 vertices depending on the
    length of the path pymeshlab was imported from, and tests on it passed or failed with the folder
    CI ran in. Every option is given, so no default is read."""
    import pymeshlab

    from slipdiff.mesh import remesh

    given = {}

    class Recording(pymeshlab.MeshSet):
        def meshing_isotropic_explicit_remeshing(self, **options):
            given.update(options, defaults=set(self.filter_parameter_values("meshing_isotropic_explicit_remeshing")))
            return super().meshing_isotropic_explicit_remeshing(**options)

    monkeypatch.setattr(pymeshlab, "MeshSet", Recording)
    out = remesh(trimesh.creation.box(), 0.2)
    assert out.is_watertight and len(out.vertices) > 8
    defaults = given.pop("defaults")
    assert set(given) == defaults, defaults - set(given)


def test_auto_remesh_takes_cad_slivers_and_leaves_even_meshes_alone(shared_meshes):
    anchor = prepare(shared_meshes / "bracket_anchor.off")  # remesh="auto" is the default
    assert any("remeshed" in r and "aspect 12.0" in r for r in anchor.repairs)
    assert float(_aspect(anchor).quantile(0.99)) < 5
    cup = prepare(shared_meshes / "container_cup.stl")
    assert not any("remeshed" in r for r in cup.repairs) and any("split long edges" in r for r in cup.repairs)
    longest = lambda m: float((m.vertices[m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)].diff(dim=1)).norm(dim=2).max())  # noqa: E731
    as_is = prepare(shared_meshes / "container_cup.stl", remesh=None)
    assert longest(as_is) > 0.3 and longest(cup) < 0.1  # every face now has vertices for an edit to move
    can = prepare(shared_meshes / "container_can.stl")  # even on the whole, but its lid is a fan of needles
    assert any("remeshed" in r and "aspect 3.6, 3.8 % needles" in r for r in can.repairs)
    assert float(_aspect(can).quantile(0.99)) < 5
    with pytest.raises(MeshError, match="'auto' or None"):
        prepare(shared_meshes / "container_cup.stl", remesh="yes")


def test_a_y_up_file_stands_with_up_y_and_lies_on_its_side_without():
    """Most OBJ and glTF exports are y-up: read as z-up, a tall box drawn y-up lies on its side."""
    from slipdiff.mesh import turned_upright
    from slipdiff.pipeline import ready_for_the_table

    box = trimesh.creation.box([0.03, 0.02, 0.05])
    upright = prepare(box.copy(), name="box", remesh=None)
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(-90), [1, 0, 0]))  # z onto y
    drawn_y_up = prepare(box, name="box", remesh=None)
    as_z_up, note = ready_for_the_table(drawn_y_up, units="m")
    assert note is None  # it rests on its side as drawn: nothing to turn
    extent = as_z_up.vertices.max(0).values - as_z_up.vertices.min(0).values
    assert extent.tolist() == pytest.approx([0.6, 1.0, 0.4], abs=1e-9)
    stood, note = ready_for_the_table(drawn_y_up, units="m", up="y")
    assert note is None and stood.repairs[-1] == "turned so that its y axis points up (up=y)"
    assert torch.allclose(stood.vertices, upright.vertices, atol=1e-12)  # the shape drawn z-up, vertex by vertex
    upside_down = turned_upright(drawn_y_up, "-y")
    assert torch.allclose(upside_down.vertices[:, 2], -stood.vertices[:, 2], atol=1e-12)
    assert turned_upright(upright, "z") is upright
    with pytest.raises(MeshError, match="up axis 'w' is not one of z, y, x, -z, -y, -x"):
        turned_upright(upright, "w")
