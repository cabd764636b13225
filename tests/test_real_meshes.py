"""Real meshes from registry packages (`slipdiff meshes --fetch`, run by the set-up): each is prepared,
its category's roles are found, and its preset compiles; a fastener drawn without a thread gets a
preset of its own."""

from functools import lru_cache

import manifold3d as mf
import numpy as np
import pytest
import torch
import trimesh

from slipdiff import detect_regions, prepare
from slipdiff.augment import augment
from slipdiff.edits import compile_edits
from slipdiff.roles import ROLES, name_regions, object_frame
from slipdiff.pipeline import _load
from slipdiff.presets import preset
from slipdiff.realmeshes import CATALOGUE, real_sources


@lru_cache(maxsize=None)
def _prepared(name: str):
    """A fetched real mesh, prepared, and its regions: once per session (each takes seconds)."""
    mesh, _ = _load(next(s for s in real_sources(None) if s.name == name))
    return mesh, detect_regions(mesh)


@pytest.mark.parametrize("entry", CATALOGUE, ids=[m.file.stem for m in CATALOGUE])
def test_a_fetched_real_mesh_is_prepared_and_its_preset_compiles(entry):
    assert entry.file.exists(), f"{entry.file} is missing: the set-up runs `slipdiff meshes --fetch`"
    mesh, regions = _prepared(entry.file.stem)
    groups = name_regions(mesh, regions, entry.category)
    assert set(groups) <= set(ROLES[entry.category]) and all(groups.values())  # the rules' contract
    sets = preset(entry.category, set(groups))
    frame = object_frame(mesh, groups, regions)
    assert len(sets) == 24
    compiled = [compile_edits(mesh, regions, groups, frame, es) for es in sets]
    assert all(len(c.constraints.handles) for c in compiled)


@pytest.mark.parametrize("name", ["side_gear", "spider_gear"])
def test_a_bevel_gear_gets_one_piece_per_tooth_although_its_root_is_a_cone(name):
    """The differential's bevel gears have 20 teeth each; the root circle of their largest face finds none."""
    mesh, regions = _prepared(f"gear_{name}")
    groups = name_regions(mesh, regions, "gear")
    teeth = [p for p in mesh.pieces(groups["teeth"][0].vertices) if len(p) > 10]
    assert len(teeth) == 20
    assert not bool(torch.isin(groups["teeth"][0].vertices, groups["body"][0].vertices).any())


def test_a_gear_blank_without_a_bore_turns_about_its_face_and_widens_about_its_axis():
    """SGI's coarse gear (read from binary Open Inventor) has no bore: the axis is its face's normal
    through the face's centroid, each of its 32 teeth is a piece of its own, and a widened blank's tips
    and body move out by the scale about that axis (the preset's edits keep no bore)."""
    mesh, regions = _prepared("gear_coarse_gear")
    groups = name_regions(mesh, regions, "gear")
    assert sorted(groups) == ["body", "teeth"] and len(mesh.pieces(groups["teeth"][0].vertices)) == 32
    frame = object_frame(mesh, groups, regions)
    d = mesh.vertices - frame.origin
    r = (d - (d @ frame.axis)[:, None] * frame.axis).norm(dim=1)
    tips = torch.tensor([float(r[piece].max()) for piece in mesh.pieces(groups["teeth"][0].vertices)])
    assert float(tips.max() - tips.min()) < 1e-3 * float(tips.mean())  # the axis is the gear's own (0.8 % off
    # through the vertices' mean)
    widen = next(e for e in preset("gear", set(groups)) if e.name == "widen x1.12 teeth scaled")
    variant = augment(mesh, [widen], regions=regions).variants[0]

    def radii(vertices):
        d = vertices - frame.origin
        r = (d - (d @ frame.axis)[:, None] * frame.axis).norm(dim=1)
        return float(r.max()), float(r[groups["body"][0].vertices].max())

    (tip, body), (tip_after, body_after) = radii(mesh.vertices), radii(variant.vertices.double())
    assert tip_after == pytest.approx(1.12 * tip, rel=2e-3) and body_after == pytest.approx(1.12 * body, rel=2e-3)
    assert variant.figures["inverted_faces"] == 0 and variant.figures["slippage_residual"] < 0.01


def test_a_needle_face_of_a_cad_export_does_not_make_a_widened_gear_fold():
    """SGI's fine gear keeps one face of no area after preparation (its corners on a line): its normal
    is rounding noise, and its probe was found inside the solid, so 'widen x1.06 teeth scaled', a
    scaling about the axis, was no variant (12 of 24 sets so). It is now a variant, as it should be."""
    mesh, regions = _prepared("gear_fine_gear")
    groups = name_regions(mesh, regions, "gear")
    widen = next(e for e in preset("gear", set(groups)) if e.name == "widen x1.06 teeth scaled")
    aug = augment(mesh, [widen], regions=regions)
    assert not aug.dropped and aug.variants[0].figures["self_intersections"] == 0
    assert aug.variants[0].figures["inverted_faces"] == 0


def test_faces_already_inside_a_cad_export_are_not_counted_against_its_variants():
    """The differential's arm has 6 faces just inside another part as drawn (after the remesh): its own
    shape, and an edit set that pushes nothing into the solid, count none; a fold is still found."""
    from slipdiff.quality import inside_faces, self_intersections

    mesh, regions = _prepared("bracket_arm")
    assert int(inside_faces(mesh, mesh.vertices).sum()) == 6 and self_intersections(mesh, mesh.vertices) == 0
    mild = next(e for e in preset("bracket", set(name_regions(mesh, regions, "bracket")))
                if e.name == "base wider x0.95, holes kept")
    assert augment(mesh, [mild], regions=regions).variants[0].figures["self_intersections"] == 0
    squashed = mesh.vertices.clone()
    squashed[:, 0] = squashed[:, 0].abs()  # one half folded onto the other
    assert self_intersections(mesh, squashed) > 100


def test_a_bolt_without_a_thread_gets_head_and_shank_edits(tmp_path):
    head = mf.Manifold.cylinder(6.0, 10.0, 10.0, 6)  # a hex head
    shank = mf.Manifold.cylinder(40.0, 4.0, 4.0, 48).translate((0, 0, -40))
    m = (head + shank).to_mesh()
    path = tmp_path / "bolt.stl"
    trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts)).export(path)
    mesh = prepare(path)
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, "fastener")
    assert {"head", "shank"} <= set(groups) and "thread" not in groups
    aug = augment(mesh, regions=regions, category="fastener")
    names = [v.edit_set.name for v in aug.variants]
    assert len(names) == 24 and any(n.startswith("head x") for n in names) and any(n.startswith("shank x") for n in names)
    for v in aug.variants:
        assert v.problem is None and v.figures["slippage_residual"] < 0.01 and v.figures["preserved_error"] < 0.01, v.edit_set.name
    moved = [float((v.vertices - mesh.vertices).norm(dim=1).max()) for v in aug.variants]
    assert min(moved) > 0.002  # every set changes the shape
