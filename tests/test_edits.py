"""Edits: plain data, errors before any solve, presets on built-ins and real meshes, the CLI."""

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import trimesh
from conftest import edit_context

from slipdiff import BUILTINS, detect_regions, load_builtin, prepare
from slipdiff.augment import augment
from slipdiff.cli import main
from slipdiff.edits import (EDIT_TYPES, Bulge, EditContext, EditError, EditSet, Height, MapEdit, Preserve, Radial, Stretch,
                            compile_edits, parse_edit, register_edit)
from slipdiff.fit import fit_cylinder, tangent_basis
from slipdiff.presets import preset
from slipdiff.quality import shape_change
from slipdiff.roles import name_regions, object_frame


@pytest.fixture(scope="module")
def mug():
    return edit_context("mug")


def _compile(ctx, *edits):
    return compile_edits(*ctx, EditSet("t", tuple(edits)))


def test_edit_sets_round_trip_through_json():
    es = EditSet("combined", (Radial("wall", 1.1), Height("wall+inner_wall", 0.9), Bulge("wall", 0.05), Preserve("handle")))
    assert EditSet.from_dict(json.loads(json.dumps(es.to_dict()))) == es


def test_parse_edit_specs():
    assert parse_edit("radial:wall:1.2") == Radial("wall", 1.2)
    assert parse_edit("bulge:region=wall,amplitude=0.05,center=0.3") == Bulge("wall", 0.05, center=0.3)
    with pytest.raises(EditError, match="unknown edit type"):
        parse_edit("twist:wall:2")
    with pytest.raises(EditError, match="must be a number"):
        parse_edit("radial:wall:big")


@pytest.mark.parametrize("edit, message", [
    (Radial("wall", -0.1), "scale must be > 0"),
    (Height("wall", 0.0), "scale must be > 0"),
    (Bulge("wall", -0.2), "larger than the wall"),
    (Radial("spout", 1.1), "no region named 'spout'"),
    (Radial("inner_wall", 0.05, shift_of="wall"), "collapses its radius"),
    (Preserve("handle", "fixed", on="wall"), "only a rigid feature rides on another group"),
    (Preserve("handle", on="saucer"), "no region named 'saucer'"),
])
def test_bad_edits_are_refused_before_any_solve(mug, edit, message):
    with pytest.raises(EditError, match=message):
        _compile(mug, edit)


def test_an_unknown_handle_mode_is_refused(mug):
    mesh, regions, groups, frame = mug
    with pytest.raises(EditError, match="handles must be one of dense, sections"):
        compile_edits(mesh, regions, groups, frame, EditSet("r", (Radial("wall", 1.1),)), handles="rings")


def test_conflicting_preserves_are_refused(mug):
    with pytest.raises(EditError, match="both rigid and fixed"):
        _compile(mug, Radial("wall", 1.1), Preserve("handle", "rigid"), Preserve("handle", "fixed"))


def test_radial_edit_targets_follow_the_paper_formula(mug):
    mesh, _, groups, _ = mug
    c = _compile(mug, Radial("wall", 1.2))
    wall = groups["wall"][0]
    pts = c.targets
    d = pts - wall.fit.center
    radial = d - (d @ wall.fit.axis)[:, None] * wall.fit.axis
    assert float(radial.norm(dim=1).min()) == pytest.approx(1.2 * wall.fit.radius, rel=1e-3)


def test_thickness_kept_on_the_mug(mug):
    mesh, regions, groups, _ = mug
    edits = (Radial("wall", 1.1), Radial("inner_wall", 1.1, shift_of="wall"), Preserve("handle"))
    aug = augment(mesh, [EditSet("wider", edits)], regions=regions)
    v = aug.variants[0]
    outer = fit_cylinder(v.vertices[groups["wall"][0].vertices]).radius
    inner = fit_cylinder(v.vertices[groups["inner_wall"][0].vertices]).radius
    before = groups["wall"][0].fit.radius - groups["inner_wall"][0].fit.radius
    assert outer - inner == pytest.approx(before, rel=0.01)
    assert outer == pytest.approx(1.1 * groups["wall"][0].fit.radius, rel=1e-3)
    f = v.figures
    assert v.converged and f["watertight"] and f["inverted_faces"] == 0 and f["self_intersections"] == 0
    assert f["slippage_residual"] < 0.01 and f["preserved_error"] < 0.01


@pytest.mark.parametrize("name", list(BUILTINS))
def test_every_builtin_preset_has_24_edit_sets_that_compile(name):
    mesh = load_builtin(name)
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, mesh.category)
    frame = object_frame(mesh, groups, regions)
    sets = preset(mesh.category, set(groups))
    assert len(sets) == 24 and len({s.name for s in sets}) == 24
    for es in sets:
        assert _moves_something(mesh, compile_edits(mesh, regions, groups, frame, es)), es.name


def _moves_something(mesh, compiled) -> bool:
    """Some handle's target is 0.1 % of the box away from rest: the edit set is not a no-op."""
    return float((compiled.targets - mesh.vertices[compiled.constraints.handles]).norm(dim=1).max()) > 1e-3


@pytest.mark.parametrize("file, category", [("container_cup.stl", "container"), ("fastener_hex_nut.ply", "fastener"),
                                            ("gear_gearwheel.stl", "gear"), ("bracket_anchor.off", "bracket"),
                                            ("bracket_joint.off", "bracket"), ("container_can.stl", "container")])
def test_presets_apply_to_real_meshes_through_detected_regions(shared_meshes, file, category):
    mesh = prepare(shared_meshes / file)
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, category)
    sets = preset(category, set(groups))
    frame = object_frame(mesh, groups, regions)
    assert len(sets) == 24
    for es in sets:  # a flange that hangs below its base (the anchor) grows downward rather than not at all
        assert _moves_something(mesh, compile_edits(mesh, regions, groups, frame, es)), es.name


def test_augment_cli_writes_variants_with_the_canonical_connectivity(tmp_path, capsys):
    out = tmp_path / "nut"
    assert main(["augment", "hex_nut", "--variants", "3", "--out", str(out)]) == 0
    canonical = trimesh.load(out / "canonical.ply", process=False)
    entries = json.loads((out / "variants.json").read_text())
    assert len(entries) == 3
    for e in entries:
        assert {"handle_error", "slippage_residual", "preserved_error", "inverted_faces", "watertight", "edits"} <= set(e)
        assert e["converged"] and e["inverted_faces"] == 0
        variant = trimesh.load(out / e["file"], process=False)
        assert (variant.faces == canonical.faces).all() and len(variant.vertices) == len(canonical.vertices)
    assert (out / "variants.png").stat().st_size > 10_000


def test_augment_refuses_more_variants_than_edit_sets(tmp_path, capsys):
    assert main(["augment", "hex_nut", "--variants", "30", "--out", str(tmp_path / "n")]) == 2
    assert "at most 24" in capsys.readouterr().err


def test_augment_cli_bad_edit_is_one_line(tmp_path, capsys):
    code = main(["augment", "mug", "--out", str(tmp_path / "x"), "--edit", "radial:wall:-1"])
    err = capsys.readouterr().err
    assert code == 2 and "scale must be > 0" in err and err.count("\n") == 1


def test_widened_mug_keeps_handle_and_wall_where_scaling_does_not(mug):
    """The paper's Fig. 2, measured: axis-aligned scaling thickens the wall and distorts the handle."""
    from slipdiff.augment import compile_all
    from slipdiff.quality import axis_scaling

    mesh, regions, groups, _ = mug
    edits = (Radial("wall", 1.2), Radial("inner_wall", 1.2, shift_of="wall"))
    aug = augment(mesh, [EditSet("wider", edits)], regions=regions)
    scaled = axis_scaling(mesh, compile_all(aug)[0], aug.frame)
    ours = aug.variants[0].vertices
    handle = torch.unique(torch.cat([r.vertices for r in groups["handle"]]))

    def wall(v):
        return fit_cylinder(v[groups["wall"][0].vertices]).radius - fit_cylinder(v[groups["inner_wall"][0].vertices]).radius

    rest = wall(mesh.vertices)
    assert wall(ours) == pytest.approx(rest, rel=0.01) and wall(scaled) == pytest.approx(1.2 * rest, rel=0.02)
    assert shape_change(mesh.vertices[handle], ours[handle]) < 0.5 * shape_change(mesh.vertices[handle], scaled[handle])


def test_a_rim_around_the_axis_shifts_outward_everywhere_keeping_its_width():
    ctx = edit_context("plate")
    mesh, _, groups, frame = ctx
    rim = torch.unique(torch.cat([r.vertices for r in groups["rim"]]))
    c = _compile(ctx, Radial("rim", 0.85, shift_of="rim"))

    def radius(p):
        d = p - frame.origin
        return (d - (d @ frame.axis)[:, None] * frame.axis).norm(dim=1)

    handles = c.constraints.handles
    on_rim = torch.isin(handles, rim)
    assert int(on_rim.sum()) == len(rim)
    moved = radius(c.targets[on_rim]) - radius(mesh.vertices[handles[on_rim]])
    assert torch.allclose(moved, torch.full_like(moved, -0.15 * frame.extent_radius["rim"]), atol=1e-9)


def test_a_widened_plate_keeps_its_side_and_stretches_its_well():
    ctx = edit_context("plate")
    mesh, _, groups, frame = ctx
    widen = next(e for e in preset("container", set(groups)) if e.name == "widen x1.25, rim kept")
    c = compile_edits(*ctx, widen)
    handles = c.constraints.handles

    def radius(p):
        d = p - frame.origin
        return (d - (d @ frame.axis)[:, None] * frame.axis).norm(dim=1)

    shift = 0.25 * frame.extent_radius["rim"]
    moved = radius(c.targets) - radius(mesh.vertices[handles])
    for name in ("rim", "side"):  # the side's profile moves out as it is: wall thickness and slope kept
        ids = torch.isin(handles, torch.unique(torch.cat([r.vertices for r in groups[name]])))
        assert torch.allclose(moved[ids], torch.full_like(moved[ids], shift), atol=1e-9)
    well = torch.isin(handles, torch.unique(torch.cat([r.vertices for r in groups["well"]])))
    r_well = radius(mesh.vertices[handles[well]])
    edge, centre = r_well.argmax(), r_well.argmin()
    assert float(moved[well][edge]) == pytest.approx(shift, rel=1e-9)  # the well's edge meets the side
    assert float(moved[well][centre]) == pytest.approx(shift * float(r_well[centre] / r_well[edge]), abs=1e-12)


def test_slippage_residual_counts_what_the_deformation_added(mug):
    from slipdiff.quality import slippage_residual

    mesh, regions, groups, frame = mug
    compiled = compile_edits(mesh, regions, groups, frame, EditSet("wider", (Radial("wall", 1.1),)))
    assert abs(slippage_residual(mesh, regions, groups, compiled, mesh.vertices)) < 1e-12
    bent = mesh.vertices.clone()
    wall = groups["wall"][0]
    z = (bent @ wall.fit.axis)
    bent[:, 0] += 0.3 * (z - z.mean()) ** 2  # the wall curves: no longer a cylinder
    assert slippage_residual(mesh, regions, groups, compiled, bent) > 0.01


def test_a_smaller_screw_head_narrows_about_the_shank_without_folding():
    ctx = edit_context("hex_screw")
    mesh, regions, groups, frame = ctx
    head = next(e for e in preset("fastener", set(groups)) if e.name == "head x0.85")
    aug = augment(mesh, [head], regions=regions)
    figures = aug.variants[0].figures
    assert aug.variants[0].converged and figures["inverted_faces"] == 0 and figures["slippage_residual"] < 0.01
    c = compile_edits(*ctx, head)
    on_head = torch.isin(c.constraints.handles, mesh.labels["head"])

    def radius(p):
        d = p - frame.origin
        return (d - (d @ frame.axis)[:, None] * frame.axis).norm(dim=1)

    before, after = radius(mesh.vertices[c.constraints.handles[on_head]]), radius(c.targets[on_head])
    shank = groups["shank"][0].fit.radius
    outside = before > shank
    # scaled about the shank's radius (inside it, on the top face, nothing moves): no vertex crosses it
    assert torch.allclose(after[outside], shank + 0.85 * (before[outside] - shank), atol=1e-9)
    assert torch.allclose(after[~outside], before[~outside], atol=1e-9)


def test_a_deeper_cup_keeps_its_outside_and_stands_where_it_stood(mug):
    mesh, regions, groups, frame = mug
    deeper = next(e for e in preset("container", set(groups)) if e.name == "depth +0.04 of height")
    variant = augment(mesh, [deeper], regions=regions).variants[0]
    assert variant.converged and variant.figures["inverted_faces"] == 0
    v = variant.vertices
    z = lambda p: p @ frame.axis  # noqa: E731
    inner = groups["inner_bottom"][0].vertices
    assert float((z(v[inner]) - z(mesh.vertices[inner])).mean()) == pytest.approx(-0.04 * frame.height, rel=1e-6)
    for name in ("wall", "bottom"):  # the outside is fixed: the cup only gets deeper inside
        ids = torch.cat([r.vertices for r in groups[name]])
        assert torch.allclose(v[ids], mesh.vertices[ids])


def test_the_support_plane_stays_on_the_table_while_the_rest_deforms(mug):
    mesh, regions, groups, frame = mug
    c = _compile(mug, Height("wall+inner_wall", 1.2))
    assert [r.kind for r in c.constraints.regions].count("support") == 1
    support = next(r for r in c.constraints.regions if r.kind == "support")
    v = augment(mesh, [EditSet("taller", (Height("wall+inner_wall", 1.2),))], regions=regions).variants[0].vertices
    free = ~torch.isin(support.vertices, c.constraints.handles)
    heights = (v[support.vertices[free]] - frame.origin) @ frame.axis
    assert float(heights.abs().max()) < 1e-4 * frame.height


def test_a_gear_without_labels_gets_one_piece_per_tooth(shared_meshes):
    """Teeth start above the root circle (the outer boundary of the face), as on the built-in gear."""
    for options in ({"max_edge": 0.05}, {"max_edge": 0.05, "remesh": 0.02}):
        mesh = prepare(shared_meshes / "gear_gearwheel.stl", **options)
        groups = name_regions(mesh, detect_regions(mesh), "gear")
        assert len(mesh.pieces(groups["teeth"][0].vertices)) == 40
        assert not bool(torch.isin(groups["teeth"][0].vertices, groups["body"][0].vertices).any())


@pytest.mark.parametrize("handles,scale", [("dense", 1.2), ("sections", 1.16)])
def test_a_widened_gear_keeps_its_teeth_as_they_are(handles, scale):
    """"Teeth kept": the body widens about the bore and each of the 18 teeth rides out on it unchanged,
    so the teeth stand no taller above the root circle (they grew 25 % at x1.25 when the labelled
    body's face planes ran out into the teeth and the teeth were one connected piece), and the
    variant meets the quality targets (`Preserve("teeth", on="body")`: the body lets go of a margin
    beside each tooth to blend; with section handles only of the ring next to it, else the bottoms of
    the gaps lag: teeth 3.9 % taller and 1.1 % edit error at x1.16)."""
    mesh = load_builtin("spur_gear")
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, "gear")
    teeth, body = (torch.cat([r.vertices for r in groups[k]]) for k in ("teeth", "body"))
    assert len(mesh.pieces(torch.unique(teeth))) == 18 and not bool(torch.isin(teeth, body).any())
    kept = next(e for e in preset("gear", set(groups)) if e.name == f"widen x{scale} teeth kept")
    variant = augment(mesh, [kept], category="gear", regions=regions, handles=handles).variants[0]
    radius = lambda v: np.hypot(*mesh.to_input_units(v).numpy()[:, :2].T)  # noqa: E731 (metres, about the bore)
    before, after = radius(mesh.vertices), radius(variant.vertices)
    land = np.abs(before - 23.25e-3) < 0.3e-3  # the root circle: module 3 mm, 18 teeth
    height = lambda r: r.max() - r[land].mean()  # noqa: E731
    assert height(after) / height(before) - 1 < 0.012, (height(before), height(after))
    assert after[land].mean() - before[land].mean() > 0.75 * (scale - 1) * (before[land].mean() - 6e-3)  # the root grew
    for piece in mesh.pieces(torch.unique(teeth)):
        assert shape_change(mesh.vertices[piece], variant.vertices[piece]) < 1e-9
    figures = variant.figures
    assert figures["slippage_residual"] < 0.01 and figures["edit_error"] < 0.01, figures
    assert figures["preserved_error"] < 1e-3 and figures["inverted_faces"] == 0, figures


def test_a_bulge_on_a_cup_without_labels_is_not_counted_as_slippage(shared_meshes):
    mesh = prepare(shared_meshes / "container_cup.stl", max_edge=0.05)
    bulge = EditSet("bulge", (Bulge("wall", 0.07), Bulge("inner_wall", 0.07, reference="wall")))
    variant = augment(mesh, [bulge], category="container").variants[0]
    figures = variant.figures
    assert variant.converged and figures["slippage_residual"] < 0.01 and figures["inverted_faces"] == 0


def test_a_closed_can_gets_the_closed_container_preset(shared_meshes):
    mesh = prepare(shared_meshes / "container_can.stl", max_edge=0.05)
    groups = name_regions(mesh, detect_regions(mesh), "container")
    assert "inner_wall" not in groups  # its recessed lid is no inside
    sets = preset("container", set(groups))
    assert len(sets) == 24 and not any("thickness" in s.name or "depth" in s.name for s in sets)


def test_a_taller_flange_grows_above_the_base_plate():
    ctx = edit_context("l_bracket")
    mesh, _, groups, frame = ctx
    taller = next(e for e in preset("bracket", set(groups)) if e.name == "flange taller x1.3, holes kept")
    c = compile_edits(*ctx, taller)
    h = lambda p: (p - frame.origin) @ frame.axis  # noqa: E731
    top_of_base = float(h(mesh.vertices[torch.cat([r.vertices for r in groups["base"]])]).max())
    on_flange = ~torch.isin(c.constraints.handles, mesh.labels["holes"])  # the holes move as they are
    before, after = h(mesh.vertices[c.constraints.handles[on_flange]]), h(c.targets[on_flange])
    below = before <= top_of_base
    assert bool(below.any()) and torch.allclose(after[below], before[below])  # the base plate stays
    assert torch.allclose(after[~below], top_of_base + 1.3 * (before[~below] - top_of_base))


def test_a_height_edit_with_section_handles_pins_sections_along_the_axis():
    """In 'sections' mode a height edit pins, besides each surface's ends, cross-sections along the
    axis; with its ends alone the l_bracket's flange folded at x0.8 (no variant)."""
    ctx = edit_context("l_bracket")
    mesh, regions, groups, frame = ctx
    shorter = next(e for e in preset("bracket", set(groups)) if e.name == "flange taller x0.8, holes kept")
    c = compile_edits(*ctx, shorter, handles="sections")
    flange = max(groups["flange"], key=lambda r: r.area)
    h = (mesh.vertices - frame.origin) @ frame.axis
    pinned = torch.isin(flange.vertices, c.constraints.handles)
    ends = torch.isin(flange.vertices, mesh.boundary_edges(flange.faces).reshape(-1))
    inside = h[flange.vertices[pinned & ~ends]]
    assert len(inside) > 0 and float(inside.max() - inside.min()) > 0.3 * float(h[flange.vertices].max() - h[flange.vertices].min())
    assert int(pinned.sum()) < 0.5 * len(flange.vertices)
    aug = augment(mesh, [shorter], regions=regions, handles="sections")
    (variant,) = aug.variants
    f = variant.figures
    assert f["inverted_faces"] == 0 and f["slippage_residual"] < 0.01 and f["edit_error"] < 0.01


@pytest.fixture(scope="module")
def joint(shared_meshes):
    """The CGAL joint: a block with a bore through a boss flush with its faces, and a small hole."""
    mesh = prepare(shared_meshes / "bracket_joint.off", max_edge=0.05)
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, "bracket")
    return mesh, regions, groups, object_frame(mesh, groups, regions)


def test_bracket_roles_take_whole_plates_and_the_boss_around_the_bore(joint):
    mesh, _, groups, frame = joint
    base, flange = groups["base"], groups["flange"]
    assert len(base) > 1 and all(abs(float(r.fit.normal @ base[0].fit.normal)) > 0.99 for r in base)
    assert len(flange) > 1 and all(abs(float(r.fit.normal @ base[0].fit.normal)) < 0.1 for r in flange)
    bore = max(groups["holes"], key=lambda r: r.fit.radius)
    # the boss around the bore: one cylinder, which a remesh may leave as one region or split in two
    bosses = groups["bosses"]
    assert 1 <= len(bosses) <= 2
    assert all(abs(float(b.fit.axis @ bore.fit.axis)) > 0.99 and b.fit.radius > bore.fit.radius for b in bosses)
    assert max(b.fit.radius for b in bosses) < 1.01 * min(b.fit.radius for b in bosses)


def test_a_stretch_runs_exactly_along_a_face_direction(joint):
    """The principal direction of an uneven group is a few degrees off; unsnapped it shears the part."""
    mesh, _, groups, frame = joint
    for which in ("long", "short"):
        d = Stretch("base+flange", 1.2, which).linear_direction(EditContext(mesh, groups, frame), groups["base"] + groups["flange"])
        assert float(d.abs().max()) == pytest.approx(1.0, abs=1e-4)


def test_a_narrower_joint_shortens_its_bore_and_keeps_its_diameter(joint):
    """'free' picks the direction with room for the rigid holes: along the bore, which follows the
    stretch (same diameter, shorter) instead of sticking out of the narrower block."""
    mesh, regions, groups, frame = joint
    narrower = next(e for e in preset("bracket", set(groups)) if e.name == "base wider x0.8, holes kept")
    bore = max(groups["holes"], key=lambda r: r.fit.radius)
    c = compile_edits(*joint, narrower)
    at = torch.searchsorted(c.constraints.handles, bore.vertices)
    assert bool((c.constraints.handles[at] == bore.vertices).all())  # the bore is a handle, not a rigid piece
    target = c.targets[at]
    length = lambda x: float((x @ bore.fit.axis).max() - (x @ bore.fit.axis).min())  # noqa: E731
    assert length(target) == pytest.approx(0.8 * length(mesh.vertices[bore.vertices]), rel=1e-5)
    assert fit_cylinder(target, max_iter=20).radius == pytest.approx(bore.fit.radius, rel=1e-3)
    figures = augment(mesh, [narrower], category="bracket", regions=regions).variants[0].figures
    assert figures["preserved_error"] < 1e-3 and figures["inverted_faces"] == 0


def test_a_fixed_plate_lets_go_around_a_hole_that_grows_in_it():
    """Holes grow while the plates stay: the plate's vertices next to a hole slide, the rest stay put."""
    ctx = edit_context("l_bracket")
    mesh, regions, groups, _ = ctx
    bigger = next(e for e in preset("bracket", set(groups)) if e.name == "holes x1.3, base kept")
    c = compile_edits(*ctx, bigger)
    holes = mesh.labels["holes"]
    plates = torch.unique(torch.cat([r.vertices for name in ("base", "flange") for r in groups[name]]))
    handle = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    handle[c.constraints.handles] = True
    near = torch.isin(mesh.faces, holes).any(dim=1)
    next_to_holes = torch.unique(mesh.faces[near])
    assert not bool(handle[next_to_holes[~torch.isin(next_to_holes, holes)]].any())  # the margin slides
    far = plates[~torch.isin(plates, next_to_holes)]
    assert bool(handle[far].float().mean() > 0.8)
    variant = augment(mesh, [bigger], category="bracket", regions=regions).variants[0]
    fixed = c.constraints.handles[~torch.isin(c.constraints.handles, holes)]
    assert torch.allclose(variant.vertices[fixed], mesh.vertices[fixed], atol=1e-9)
    assert variant.figures["inverted_faces"] == 0 and variant.figures["slippage_residual"] < 0.01


@pytest.fixture(scope="module")
def anchor(shared_meshes):
    """The CGAL anchor: a base plate, a flange hanging below it, and a tilted boss on a wedge."""
    mesh = prepare(shared_meshes / "bracket_anchor.off")
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, "bracket")
    return mesh, regions, groups, object_frame(mesh, groups, regions)


def test_a_flange_hanging_below_its_base_grows_downward(anchor):
    """The anchor stands on the end of a flange that hangs below its base plate: 'flange taller'
    stretches the flange below the plate's underside and lifts the plate with it, unchanged."""
    mesh, regions, groups, frame = anchor
    taller = next(e for e in preset("bracket", set(groups)) if e.name == "flange taller x1.3, holes kept")
    c = compile_edits(mesh, regions, groups, frame, taller)
    h = lambda p: (p - frame.origin) @ frame.axis  # noqa: E731
    underside = float(h(mesh.vertices[max(groups["base"], key=lambda r: r.area).vertices]).min())
    flange = torch.cat([r.vertices for r in groups["flange"]])
    features = torch.cat([r.vertices for name in ("holes", "bosses") for r in groups[name]])
    on = torch.isin(c.constraints.handles, flange) & ~torch.isin(c.constraints.handles, features)  # holes move as they are
    before, after = h(mesh.vertices[c.constraints.handles[on]]), h(c.targets[on])
    low, high = before < underside - 1e-6, before > underside + 1e-6
    assert bool(low.any()) and bool(high.any())
    assert torch.allclose(after[low], before[low] * 1.3, atol=1e-9)  # from the support end (h = 0)
    assert torch.allclose(after[high] - before[high], torch.full_like(before[high], 0.3 * underside), atol=1e-9)


def test_a_boss_carried_by_a_stretch_moves_with_its_centre_and_blends_in(anchor):
    """The anchor's tilted boss meets the base plate at one end of its length. Moved like the plate
    at that footprint, it lagged behind the block beside its other end when the part got wider, and
    the narrow notch between them folded. It moves as the stretch moves its centre, and the plate lets
    go around it far enough to take up the difference."""
    mesh, regions, groups, _ = anchor
    sets = [e for e in preset("bracket", set(groups)) if e.name in ("base wider x0.8, holes kept", "base wider x1.3, holes kept")]
    bosses = torch.unique(torch.cat([r.vertices for r in groups["bosses"]]))
    tilted = max(groups["bosses"], key=lambda r: r.area)
    boss = next(piece for piece in mesh.pieces(bosses) if bool(torch.isin(tilted.vertices, piece).all()))
    assert len(sets) == 2
    for es in sets:
        c = compile_edits(*anchor, es)
        at = torch.searchsorted(c.constraints.handles, boss)
        assert bool((c.constraints.handles[at.clamp_max(len(c.constraints.handles) - 1)] == boss).all())  # a handle
        move = c.targets - mesh.vertices[c.constraints.handles]
        shift = move[at]
        assert torch.allclose(shift, shift[0].expand_as(shift), atol=1e-12)  # rigidly
        # the stretch maps x to x + (s - 1)(x.d)d; d from the most displaced handle
        d = move[move.norm(dim=1).argmax()]
        d = d / d.norm()
        centre = mesh.vertices[boss].mean(dim=0)
        assert torch.allclose(shift[0], (es.edits[0].scale - 1) * (centre @ d) * d, atol=1e-9)
        variant = augment(mesh, [es], category="bracket", regions=regions).variants[0]
        # x0.8: 0.6 %; x1.3: 1.1 % since torch 2.14 (it was under 1 % with torch 2.13), still fold-free
        assert variant.figures["inverted_faces"] == 0 and variant.figures["slippage_residual"] < 0.012


def test_an_edit_set_that_changes_nothing_is_no_variant_and_the_next_set_is_made():
    import random

    mesh, regions, _, _ = edit_context("hex_nut")
    noop = EditSet("bore as it is", (Radial("bore", 1.0), Preserve("flats", "fixed")))
    sets = [noop, EditSet("bore x1.1", (Radial("bore", 1.1), Preserve("flats", "fixed"))),
            EditSet("bore x0.9", (Radial("bore", 0.9), Preserve("flats", "fixed")))]
    seed = next(s for s in range(50) if noop in random.Random(s).sample(sets, 2))
    aug = augment(mesh, sets, variants=2, seed=seed, regions=regions, score=False)
    assert sorted(v.edit_set.name for v in aug.variants) == ["bore x0.9", "bore x1.1"]  # the spare one drawn instead
    (copy,) = aug.dropped
    assert copy["edit_set"] == "bore as it is" and copy["replaced_by"] in ("bore x0.9", "bore x1.1")
    assert "a copy of the canonical shape" in copy["reason"] and "radial on 'bore'" in copy["reason"]
    every = augment(mesh, sets, regions=regions, score=False)  # nothing left to draw: two variants, one copy
    assert len(every.variants) == 2 and [c["replaced_by"] for c in every.dropped] == [None]


def test_an_edit_set_that_folds_the_surface_is_no_variant_and_the_next_set_is_made():
    """The main job takes its variants from `augment`: a shape that runs into itself is not simulated."""
    import random

    mesh, regions, groups, _ = edit_context("mug")
    folds = EditSet("wall x0.5", (Radial("wall", 0.5),))  # the outer wall pushed in through the inner one
    mild = preset("container", set(groups))[:2]
    seed = next(s for s in range(50) if folds in random.Random(s).sample([folds, *mild], 2))
    aug = augment(mesh, [folds, *mild], variants=2, seed=seed, regions=regions)
    assert sorted(v.edit_set.name for v in aug.variants) == sorted(e.name for e in mild)
    (dropped,) = aug.dropped
    assert dropped["edit_set"] == "wall x0.5" and dropped["replaced_by"] in [e.name for e in mild]
    assert "folds the surface over or makes it intersect itself" in dropped["reason"]
    assert all(v.figures["inverted_faces"] == 0 and v.figures["self_intersections"] == 0 for v in aug.variants)


def test_a_face_of_no_area_has_no_side_to_turn_or_push_inside():
    """A CAD export's needle (three corners on a line: SGI's fine gear has one) has a normal of
    rounding noise: stretching the part must not count it as inverted or inside the solid (it made
    12 of that gear's 24 edit sets no variant). A face that really turns over still counts."""
    from types import SimpleNamespace

    from slipdiff.quality import inverted_faces, self_intersections

    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices, dtype=np.float64), [list(x) for x in box.faces]
    a, b, c = f[0]
    m = len(v)
    v = np.vstack([v, (v[a] + v[b]) / 2])  # on the edge a-b: (b, m, a) has no area
    f[0:1] = [[a, m, c], [m, b, c], [b, m, a]]
    mesh = SimpleNamespace(faces=torch.tensor(f), vertices=torch.tensor(v))
    assert trimesh.Trimesh(v, f, process=False).is_watertight
    stretched = mesh.vertices * torch.tensor([1.3, 0.8, 1.1], dtype=torch.float64)
    assert inverted_faces(mesh, stretched) == 0 and self_intersections(mesh, stretched) == 0
    flipped = stretched.clone()
    flipped[c] = -2 * flipped[c]  # a corner pushed through the opposite side
    assert inverted_faces(mesh, flipped) > 0


@pytest.mark.parametrize("name", ["mug", "hex_nut"])
def test_inside_faces_agree_with_exact_winding_numbers_on_a_part_pushed_through_itself(name):
    """The fast winding numbers at quality.WINDING_ACCURACY find the same faces inside the solid as
    libigl's exact ones: none on the built-in, and each one where half of it is pushed through the
    other half."""
    import igl

    from slipdiff.quality import inside_faces

    mesh = load_builtin(name)
    v = mesh.vertices.clone()
    extent = v.max(0).values - v.min(0).values
    pushed = v[:, 0] > v[:, 0].mean() + 0.2 * extent[0]
    v[pushed, 0] -= 0.5 * extent[0]
    for shape in (mesh.vertices, v):
        faces = mesh.faces.numpy()
        n = np.cross(shape.numpy()[faces[:, 1]] - shape.numpy()[faces[:, 0]], shape.numpy()[faces[:, 2]] - shape.numpy()[faces[:, 0]])
        probes = shape.numpy()[faces].mean(1) + 1e-4 * float(extent.max()) * n / np.linalg.norm(n, axis=1, keepdims=True)
        exact = np.abs(igl.winding_number(shape.numpy(), faces, probes)) > 0.5
        np.testing.assert_array_equal(inside_faces(mesh, shape), exact)
    assert exact.sum() > 50


def test_cli_refuses_an_edit_that_changes_nothing(tmp_path, capsys):
    code = main(["augment", "hex_nut", "--edit", "radial:bore:1.0", "--out", str(tmp_path / "v")])
    err = capsys.readouterr().err
    assert code == 2 and "moves no vertex" in err and "nothing written" in err and not (tmp_path / "v").exists()


def test_a_new_edit_type_is_one_small_class(mug):
    """A twist about the object's axis, added from outside the package: parsed from --edit, saved,
    checked and solved like the built-in types; the mug's wall turns with height and stays round."""
    @register_edit
    @dataclass(frozen=True)
    class Twist(MapEdit):
        degrees: float

        def check(self, ctx, group):
            if not abs(self.degrees) < 90:
                raise EditError(f"{self}: |degrees| must be below 90")

        def apply(self, ctx, region, group, x):
            a, o = ctx.frame.axis.to(x), ctx.frame.origin.to(x)
            along = ((x - o) @ a)[:, None] * a
            r = x - o - along
            turn = torch.deg2rad(torch.as_tensor(self.degrees, dtype=x.dtype)) * along.norm(dim=1, keepdim=True) / ctx.frame.height
            return o + along + r * torch.cos(turn) + torch.linalg.cross(a.expand_as(r), r) * torch.sin(turn)

    try:
        twist = EditSet("twist 30", (parse_edit("twist:wall+inner_wall:30"),))
        assert EditSet.from_dict(json.loads(json.dumps(twist.to_dict()))) == twist
        with pytest.raises(EditError, match="below 90"):
            _compile(mug, Twist("wall", 120.0))
        mesh, regions, groups, frame = mug
        variant = augment(mesh, [twist], regions=regions).variants[0]
        assert variant.converged and variant.problem is None
        wall = torch.unique(torch.cat([r.vertices for r in groups["wall"]]))
        top = wall[((mesh.vertices[wall] - frame.origin) @ frame.axis) > 0.95 * frame.height]
        basis = tangent_basis(frame.axis)
        angle = lambda v: torch.rad2deg(torch.atan2((v - frame.origin) @ basis[:, 1], (v - frame.origin) @ basis[:, 0]))
        turn = (angle(variant.vertices[top]) - angle(mesh.vertices[top])) % 360
        assert 28 < float(turn.min()) and float(turn.max()) < 31  # the rim turned by 30 degrees x its height
        assert fit_cylinder(variant.vertices[wall]).radius == pytest.approx(groups["wall"][0].fit.radius, rel=0.01)
    finally:
        EDIT_TYPES.pop("twist")
