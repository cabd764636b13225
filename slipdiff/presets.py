"""Per-category presets: 24 edit sets each, reproducing the behaviours of the paper's Fig. 3.

A preset picks its family from the named regions a mesh has (a cup or a plate, a screw or a nut), so
it applies to any mesh of the category whose regions `name_regions` can name, not only to built-ins.
"""

from __future__ import annotations

from .edits import Bulge, EditSet, EditError, Height, Offset, Preserve, Radial, Stretch

CATEGORIES = ("gear", "fastener", "bracket", "container")


def preset(category: str, names: set[str]) -> list[EditSet]:
    """The 24 edit sets of `category` for a mesh whose named regions are `names`."""
    families = _FAMILIES.get(category)
    if families is None:
        raise EditError(f"no preset for category {category!r}; choose one of {', '.join(CATEGORIES)}")
    for needed, build in families:
        if needed <= names:
            return build(names)
    missing = "; or ".join(f"{{{', '.join(sorted(n))}}} (missing {', '.join(sorted(n - names))})" for n, _ in families)
    raise EditError(f"this mesh is not a {category} that the preset can edit: it needs regions {missing}; "
                    f"it has {', '.join(sorted(names)) or 'none'}. Check the category, or name the edits with --edit")


def _cup(names):
    # The handle is left to the solver: its similarity term keeps it within 0.7 % of its shape
    # (measured), where a rigid handle would fight the wall it is rooted in and fold the wall.
    keep = ()
    sets = []
    for s in (0.85, 0.92, 1.08, 1.15):
        sets.append(EditSet(f"radius x{s} wall thickness kept", (Radial("wall", s), Radial("inner_wall", s, shift_of="wall")) + keep))
        sets.append(EditSet(f"radius x{s} wall thickness scaled", (Radial("wall", s), Radial("inner_wall", s)) + keep))
    for s in (0.8, 0.9, 1.1, 1.2):
        sets.append(EditSet(f"height x{s}", (Height("wall+inner_wall", s),)))
    for r, h in ((0.9, 1.15), (1.1, 0.85), (1.12, 1.12), (0.88, 0.88)):
        sets.append(EditSet(f"radius x{r} height x{h}", (Radial("wall", r), Radial("inner_wall", r, shift_of="wall"),
                                                        Height("wall+inner_wall", h))))
    for a in (-0.05, 0.04, 0.07, 0.1):
        sets.append(EditSet(f"bulge {a:+}", (Bulge("wall", a), Bulge("inner_wall", a, reference="wall")) + keep))
    depth = ("inner_bottom",) if "inner_bottom" in names else ()
    # the outside stays as it is (else the inner bottom would carry the whole cup with it)
    outside = tuple(Preserve(name, "fixed") for name in ("wall", "bottom") if name in names)
    for d in (-0.04, -0.02, 0.02, 0.04):
        edits = (Offset("inner_bottom", d),) if depth else (Height("inner_wall", 1 - d),)
        sets.append(EditSet(f"depth {-d:+} of height", edits + outside + keep))
    return sets


def _can(names):
    """A closed container (a can, a bottle): radius, height, both, and bulges of its wall."""
    ends = "".join(f"+{name}" for name in ("rim", "bottom") if name in names)  # the lid and base scale with the wall
    top = "+rim" if "rim" in names else ""
    sets = [EditSet(f"radius x{s}", (Radial("wall" + ends, s),)) for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15)]
    sets += [EditSet(f"height x{h}", (Height("wall" + top, h),)) for h in (0.8, 0.9, 0.95, 1.05, 1.1, 1.2)]
    for r, h in ((0.9, 1.15), (1.1, 0.85), (1.12, 1.12), (0.88, 0.88), (0.95, 1.1), (1.05, 0.9)):
        sets.append(EditSet(f"radius x{r} height x{h}", (Radial("wall" + ends, r), Height("wall" + top, h))))
    sets += [EditSet(f"bulge {a:+}", (Bulge("wall", a),)) for a in (-0.05, -0.03, 0.03, 0.05, 0.07, 0.1)]
    return sets


def _widen(s, names):
    """A plate widened s times at the rim: rim and side move out as they are (the side where a mesh
    names it; elsewhere the solver carries it), well and base stretch."""
    return tuple(Radial(region, s, shift_of="rim") for region in ("rim", "side", "well", "base") if region in names)


def _plate(names):
    sets = []
    widen = (0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25)
    for s in widen:
        sets.append(EditSet(f"widen x{s}, rim kept", _widen(s, names)))
    for d in (0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1):
        sets.append(EditSet(f"deepen {d} of height", (Offset("well", -d), Offset("base", -d), Preserve("rim", "fixed"))))
    for s, d in zip(widen, (0.02, 0.04, 0.06, 0.08, 0.02, 0.04, 0.06, 0.08)):
        sets.append(EditSet(f"widen x{s} deepen {d}", _widen(s, names) + (Offset("well", -d), Offset("base", -d))))
    return sets


def _gear(names):
    sets = []
    widen = (0.88, 0.94, 1.06, 1.12, 1.18, 1.25)
    for s in widen:
        sets.append(EditSet(f"widen x{s} teeth scaled", (Radial("teeth+body", s, keep_radius="bore"), Preserve("bore"))))
    # teeth of kept thickness only move apart: shrinking would push them into each other
    for s in (1.04, 1.08, 1.12, 1.16, 1.2, 1.25):
        sets.append(EditSet(f"widen x{s} teeth kept", (Radial("body", s, keep_radius="bore"),
                                                      Radial("teeth", s, shift_of="body", keep_radius="bore"), Preserve("bore"))))
    for h in (0.7, 0.8, 0.9, 1.1, 1.25, 1.4):
        sets.append(EditSet(f"face width x{h}", (Height("teeth+body+bore", h),)))
    for s, h in zip(widen, (1.2, 0.85, 1.15, 0.9, 1.1, 0.8)):
        sets.append(EditSet(f"widen x{s} face width x{h}", (Radial("teeth+body", s, keep_radius="bore"),
                                                           Preserve("bore"), Height("teeth+body+bore", h))))
    return sets


def _screw(names):
    sets = []
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.2):
        # about the shank's radius, so the head's underside narrows without reaching into the shank
        sets.append(EditSet(f"head x{s}", (Radial("head", s, keep_radius="shank"), Preserve("thread"), Preserve("shank"))))
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15):
        sets.append(EditSet(f"thread and shank x{s}", (Radial("thread+shank", s), Preserve("head"))))
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15):
        sets.append(EditSet(f"thread x{s}, shank kept (countersunk)", (Radial("thread", s), Preserve("shank"), Preserve("head"))))
    for d in (-0.1, -0.06, -0.03, 0.03, 0.06, 0.1):
        sets.append(EditSet(f"length {d:+} of height, pitch kept", (Offset("head", d), Preserve("thread"))))
    return sets


def _ring(names):
    """A round nut, a washer, a spacer: a bore inside a wider cylinder."""
    sets = []
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25):
        sets.append(EditSet(f"outside x{s}, bore kept", (Radial("outer", s, keep_radius="bore"), Preserve("bore", "fixed"))))
    for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2):
        sets.append(EditSet(f"bore x{s}, outside kept", (Radial("bore", s), Preserve("outer", "fixed"))))
    for h in (0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3):
        sets.append(EditSet(f"height x{h}", (Height("outer+bore", h),)))
    return sets


def _bolt(names):
    """A fastener drawn without a thread (a head on a plain shank, as many CAD exports are)."""
    sets = []
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.2):
        sets.append(EditSet(f"head x{s}", (Radial("head", s, keep_radius="shank"), Preserve("shank"))))
    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15):
        sets.append(EditSet(f"shank x{s}, head kept", (Radial("shank", s), Preserve("head"))))
    for d in (-0.1, -0.06, -0.03, 0.03, 0.06, 0.1):
        sets.append(EditSet(f"length {d:+} of height", (Offset("head", d),)))
    for h, s in ((0.9, 0.9), (1.1, 1.1), (0.9, 1.1), (1.1, 0.9), (0.95, 1.05), (1.05, 0.95)):
        sets.append(EditSet(f"head x{h} shank x{s}", (Radial("head", h, keep_radius="shank"), Radial("shank", s))))
    return sets


def _nut(names):
    sets = []
    for s in (0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3):
        # the nut grows around its bore, which stays where it is (a rigid bore would be pulled open)
        sets.append(EditSet(f"flats x{s}, bore kept", (Radial("flats", s, keep_radius="bore"), Preserve("bore", "fixed"))))
    for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2):
        sets.append(EditSet(f"bore x{s}, flats kept", (Radial("bore", s), Preserve("flats", "fixed"))))
    for h in (0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3):
        sets.append(EditSet(f"height x{h}", (Height("flats+bore", h),)))
    return sets


def _bracket(names):
    # a boss (the wall around a hole) moves with its hole, as it is, and stays where it is while the
    # hole inside it grows or shrinks
    bosses = "bosses" in names
    keep = (Preserve("holes"),) + ((Preserve("bosses"),) if bosses else ())
    plates = "base+flange" if "flange" in names else "base"
    sets = []
    for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3):
        sets.append(EditSet(f"base wider x{s}, holes kept", (Stretch(plates, s, "free"),) + keep))
    for s in (0.7, 0.8, 0.85, 0.9, 1.1, 1.15, 1.2, 1.3):
        sets.append(EditSet(f"holes x{s}, base kept", (Radial("holes", s), Preserve(plates, "fixed"))
                            + ((Preserve("bosses", "fixed"),) if bosses else ())))
    for h in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3):
        region = "flange" if "flange" in names else "base"
        # a flange grows away from the base plate, which keeps its shape
        plate = "base" if region == "flange" else None
        sets.append(EditSet(f"{region} taller x{h}, holes kept", (Height(region, h, keep_height=plate),) + keep))
    return sets


_FAMILIES = {
    "container": [({"wall", "inner_wall"}, _cup), ({"rim", "well", "base"}, _plate), ({"wall"}, _can)],
    "gear": [({"teeth", "body", "bore"}, _gear)],
    "fastener": [({"head", "shank", "thread"}, _screw), ({"bore", "flats"}, _nut), ({"head", "shank"}, _bolt),
                 ({"bore", "outer"}, _ring)],
    "bracket": [({"base", "holes"}, _bracket)],
}
