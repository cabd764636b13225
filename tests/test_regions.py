"""Region detection on the real third-party meshes and on the built-in objects."""

import numpy as np
import pytest
import torch

from slipdiff import detect_regions, load_builtin, prepare


def _regions(path):
    mesh = prepare(path)
    return mesh, detect_regions(mesh)


def _parallel(a, b, tol=0.999):
    return abs(float(torch.as_tensor(a) @ torch.as_tensor(b, dtype=torch.float64))) > tol


def _share(mesh, regions):
    return sum(r.area for r in regions) / mesh.to_trimesh().area


def test_every_face_belongs_to_exactly_one_region(shared_meshes):
    mesh, regions = _regions(shared_meshes / "bracket_anchor.off")
    faces = torch.cat([r.faces for r in regions])
    assert len(faces) == mesh.num_faces and len(torch.unique(faces)) == mesh.num_faces


def test_hex_nut_bore_and_outer_faces(shared_meshes):
    mesh, regions = _regions(shared_meshes / "fastener_hex_nut.ply")
    bores = [r for r in regions if r.kind == "cylinder" and r.inward]
    assert len(bores) == 1
    bore = bores[0]
    # independent estimate: radial distance of the vertices nearest the bore's axis
    v = mesh.vertices - bore.fit.center
    radial = (v - (v @ bore.fit.axis)[:, None] * bore.fit.axis).norm(dim=1)
    inner = radial[radial < radial.median()]
    assert bore.fit.radius == pytest.approx(float(inner.median()), rel=0.01)
    assert bore.fit.converged
    planes = [r for r in regions if r.kind == "plane" and r.area > 0.03 * mesh.to_trimesh().area]
    flats = [p for p in planes if abs(float(p.fit.normal @ bore.fit.axis)) < 1e-3]
    ends = [p for p in planes if _parallel(p.fit.normal, bore.fit.axis)]
    # pyvista's "hex" nut is in fact octagonal: its flats are equal and evenly spaced about the bore
    assert len(flats) == 8 and len(ends) == 2
    assert np.allclose([f.area for f in flats], flats[0].area, rtol=1e-3)
    uv = torch.stack([f.fit.normal for f in flats]) @ _basis(bore.fit.axis)
    angles = np.sort(np.degrees(np.arctan2(uv[:, 1].numpy(), uv[:, 0].numpy())) % 360)
    assert np.allclose(np.diff(np.r_[angles, angles[0] + 360]), 45.0, atol=0.5)


def _basis(axis):
    helper = torch.tensor([1.0, 0, 0], dtype=torch.float64) if abs(axis[0]) < 0.9 else torch.tensor([0, 1.0, 0], dtype=torch.float64)
    u = torch.linalg.cross(axis, helper)
    u = u / u.norm()
    return torch.stack([u, torch.linalg.cross(axis, u)], dim=1)


@pytest.mark.parametrize("name, outer_radius", [("container_cup.stl", 0.027), ("container_can.stl", 0.025)])
def test_container_walls(shared_meshes, name, outer_radius):
    mesh, regions = _regions(shared_meshes / name)
    walls = [r for r in regions if r.kind == "cylinder" and not r.inward]
    wall = max(walls, key=lambda r: r.area)
    assert wall.fit.radius * mesh.scale == pytest.approx(outer_radius, rel=0.01)
    assert _parallel(wall.fit.axis, [0, 0, 1])
    assert wall.area / mesh.to_trimesh().area > 0.4
    if name == "container_cup.stl":  # an open cup: its inner wall faces the axis
        inner = max((r for r in regions if r.kind == "cylinder" and r.inward), key=lambda r: r.area)
        assert inner.fit.radius < wall.fit.radius and _parallel(inner.fit.axis, [0, 0, 1])


def test_anchor_bracket_holes(shared_meshes):
    mesh, regions = _regions(shared_meshes / "bracket_anchor.off")
    holes = [r for r in regions if r.kind == "cylinder" and r.inward]
    assert len(holes) >= 5
    small = [h for h in holes if h.fit.radius < 0.08]
    assert len(small) == 4 and all(h.fit.radius == pytest.approx(0.06, rel=0.02) for h in small)
    assert all(h.rms < 1e-3 for h in holes)


def test_gear_body_and_bore(shared_meshes):
    mesh, regions = _regions(shared_meshes / "gear_gearwheel.stl")
    thin = torch.tensor([0, 0, 1.0], dtype=torch.float64)  # the gear is 8 mm thick along z
    faces = [r for r in regions if r.kind == "plane" and _parallel(r.fit.normal, thin)]
    body = sorted(faces, key=lambda r: -r.area)[:2]
    assert _share(mesh, body) > 0.45
    bore = [r for r in regions if r.kind == "cylinder" and r.inward]
    assert len(bore) == 1 and _parallel(bore[0].fit.axis, thin)
    assert bore[0].fit.radius * mesh.scale == pytest.approx(6.0, rel=0.01)


@pytest.mark.parametrize(
    "name, label, kind, radius_mm",
    [("mug", "wall", "cylinder", 36.0), ("mug", "inner_wall", "cylinder", 32.0), ("mug", "bottom", "plane", None),
     ("hex_nut", "bore", "cylinder", 8.0), ("l_bracket", "base", "plane", None), ("spur_gear", "bore", "cylinder", 6.0),
     ("hex_screw", "shank", "cylinder", 6.0), ("plate", "base", "plane", None)],
)
def test_builtin_regions_match_their_labels(name, label, kind, radius_mm):
    mesh = load_builtin(name)
    regions = detect_regions(mesh)
    named = [r for r in regions if r.name == label and r.kind == kind]
    assert named, f"no {kind} region named {label}"
    best = max(named, key=lambda r: r.area)
    covered = np.unique(np.concatenate([r.vertices.numpy() for r in named]))
    assert np.isin(mesh.labels[label].numpy(), covered).mean() > 0.85
    if radius_mm:
        assert best.fit.radius * mesh.scale * 1000 == pytest.approx(radius_mm, rel=0.005)


def test_bracket_holes_are_inward_cylinders():
    mesh = load_builtin("l_bracket")
    holes = [r for r in detect_regions(mesh) if r.kind == "cylinder" and r.inward]
    assert len(holes) == 4
    assert all(h.fit.radius * mesh.scale * 1000 == pytest.approx(4.0, rel=0.005) and h.name == "holes" for h in holes)


def test_a_free_form_label_gets_no_primitives():
    """The screw's thread is a helicoid: small patches of it would pass for cylinders and spheres."""
    screw = load_builtin("hex_screw")
    regions = detect_regions(screw)
    on_thread = [r for r in regions if r.name == "thread"]
    assert on_thread and all(r.kind in ("other", "plane") for r in on_thread)
    screw.freeform = ()
    assert sum(r.kind in ("cylinder", "sphere") and r.name == "thread" for r in detect_regions(screw)) > 10


def _same_regions(a, b) -> bool:
    def fields(r):
        fit = {k: v.tolist() if torch.is_tensor(v) else v for k, v in vars(r.fit).items()} if r.fit is not None else None
        return r.kind, r.faces.tolist(), r.vertices.tolist(), r.rms, r.area, r.inward, r.name, fit
    return [fields(r) for r in a] == [fields(r) for r in b]


def test_cached_regions_are_the_detected_ones_found_once_per_mesh_and_options(tmp_path, monkeypatch):
    """The cache gives what detection gives, runs it once per mesh and options, and again for a moved
    vertex or other options."""
    from slipdiff import regions as regions_module

    monkeypatch.setenv("SLIPDIFF_CACHE", str(tmp_path))
    mesh = load_builtin("hex_nut")
    fresh = detect_regions(mesh)
    calls = []
    detect = regions_module.detect_regions
    monkeypatch.setattr(regions_module, "detect_regions", lambda m, **o: calls.append(o) or detect(m, **o))
    assert _same_regions(regions_module.cached_regions(mesh), fresh) and len(calls) == 1
    assert _same_regions(regions_module.cached_regions(load_builtin("hex_nut")), fresh) and len(calls) == 1
    files = list((tmp_path / "regions").glob("hex_nut-*.pkl"))
    assert len(files) == 1
    regions_module.cached_regions(mesh, tol=0.002)
    moved = load_builtin("hex_nut")
    moved.vertices[0] += 1e-3
    regions_module.cached_regions(moved)
    assert len(calls) == 3 and len(list((tmp_path / "regions").glob("*.pkl"))) == 3
