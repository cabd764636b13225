"""Per-category presets: 24 edit sets each, reproducing the behaviours of the paper's Fig. 3, as fixed
points of a continuous parameter space.

A preset is a set of edit families (a cup's "radius, wall thickness kept", "height", "bulge", ...).
Each family builds an edit set from a few numbers (`Family.build`) and says the range each number may
take (`Family.ranges`, the span of the preset's own values, which are known to give sound shapes);
the preset is 24 fixed points of those families (`Preset.points`). `Preset.draw` draws any number of
new points from a `torch.Generator` (a family with the share the preset gives it, its numbers uniform
in their ranges), and `Preset.edit_set` applies a point: the same point gives the same edit set.

A preset picks its families from the named regions a mesh has (a cup or a plate, a screw or a nut),
so it applies to any mesh of the category whose regions `name_regions` can name, not only to built-ins.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch

from .defaults import CATEGORIES
from .edits import Bulge, EditError, EditSet, Height, Offset, Preserve, Radial, Stretch


@dataclass(frozen=True)
class Family:
    """One kind of edit set: build(names, **values) -> EditSet, and the range of each value."""

    name: str
    build: Callable[..., EditSet]
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Preset:
    """The families of a category for one mesh (its region names), and the preset's fixed points."""

    category: str
    names: frozenset
    families: dict[str, Family]
    points: tuple[dict, ...]  # {"family": name, **values}, in the preset's order

    def __reduce__(self):
        # the families' builders are lambdas: a copy (a DataLoader worker's) is built again from the
        # category, the region names and the ranges
        ranges = {n: dict(f.ranges) for n, f in self.families.items()}
        return _restore, (self.category, set(self.names), ranges)

    def edit_set(self, point: dict) -> EditSet:
        """The edit set of a point {"family": name, **values}; values outside the family's ranges are refused."""
        family = self.families.get(point.get("family"))
        if family is None:
            raise EditError(f"the {self.category} preset has no family {point.get('family')!r}; "
                            f"it has {', '.join(self.families)}")
        values = {k: v for k, v in point.items() if k != "family"}
        if set(values) != set(family.ranges):
            raise EditError(f"family {family.name!r} takes {', '.join(family.ranges) or 'no values'}, got {', '.join(values)}")
        for k, v in values.items():
            lo, hi = family.ranges[k]
            if not lo - 1e-9 <= v <= hi + 1e-9:
                raise EditError(f"family {family.name!r}: {k} = {v:g} is outside what the preset allows ({lo:g} to {hi:g})")
        return family.build(self.names, **values)

    def edit_sets(self) -> list[EditSet]:
        return [self.edit_set(p) for p in self.points]

    def restricted(self, ranges: dict[str, tuple[float, float]]) -> Preset:
        """The same preset with narrower ranges: {"family.value": (lo, hi)} or {"value": (lo, hi)} for
        every family that has it; a range wider than the preset allows is refused."""
        families = {}
        used = set()
        for name, family in self.families.items():
            new = dict(family.ranges)
            for key, (lo, hi) in ranges.items():
                target, _, value = key.rpartition(".")
                if value in new and target in ("", name):
                    allowed = family.ranges[value]
                    if lo > hi or lo < allowed[0] - 1e-9 or hi > allowed[1] + 1e-9:
                        raise EditError(f"range {key} = ({lo:g}, {hi:g}) is outside what the {self.category} preset allows "
                                        f"for {name!r} ({allowed[0]:g} to {allowed[1]:g})")
                    new[value] = (float(lo), float(hi))
                    used.add(key)
            families[name] = new
        unknown = set(ranges) - used
        if unknown:
            raise EditError(f"no family of the {self.category} preset has {', '.join(sorted(unknown))}; "
                            f"its values: {', '.join(sorted(f'{n}.{v}' for n, f in self.families.items() for v in f.ranges))}")
        return self.with_ranges(families)

    def widened(self, reach: float) -> Preset:
        """The same preset with every range `reach` times as wide about its centre (1: the span of the
        preset's own points, known to give sound shapes; wider draws more shapes that fail the
        pre-simulation checks, and reaches shapes farther from the canonical one)."""
        if not reach >= 1:
            raise EditError(f"reach = {reach:g}: the space can only be widened (reach >= 1)")
        return self.with_ranges({name: {v: ((lo + hi) / 2 - reach * (hi - lo) / 2, (lo + hi) / 2 + reach * (hi - lo) / 2)
                                        for v, (lo, hi) in family.ranges.items()}
                                 for name, family in self.families.items()})

    def with_ranges(self, ranges: dict[str, dict[str, tuple[float, float]]]) -> Preset:
        """The same families and points with the given ranges, {family: {value: (lo, hi)}}, unchecked."""
        families = {n: Family(n, f.build, ranges[n]) for n, f in self.families.items()}
        return Preset(self.category, self.names, families, self.points)

    def draw(self, generator: torch.Generator, count: int = 1) -> list[dict]:
        """`count` new points: a family with the share of the preset's points it has, each of its values
        uniform in its range."""
        if count < 1:
            return []
        names = [p["family"] for p in self.points]
        weights = torch.tensor([names.count(n) for n in self.families], dtype=torch.float64)
        picks = torch.multinomial(weights, count, replacement=True, generator=generator)
        out = []
        for k in picks.tolist():
            family = list(self.families.values())[k]
            u = torch.rand(len(family.ranges), generator=generator, dtype=torch.float64)
            out.append({"family": family.name, **{v: round(lo + float(x) * (hi - lo), 6)
                                                  for (v, (lo, hi)), x in zip(family.ranges.items(), u)}})
        return out


def _restore(category: str, names: set, ranges: dict) -> Preset:
    return category_preset(category, names).with_ranges(ranges)


def _spans(points: list[dict]) -> dict[str, dict[str, tuple[float, float]]]:
    """Per family, the span of each value over the preset's points."""
    spans: dict[str, dict] = {}
    for p in points:
        family = spans.setdefault(p["family"], {})
        for k, v in p.items():
            if k != "family":
                lo, hi = family.get(k, (v, v))
                family[k] = (min(lo, v), max(hi, v))
    return spans


def category_preset(category: str, names: set[str]) -> Preset:
    """The preset of `category` for a mesh whose named regions are `names`."""
    kinds = _KINDS.get(category)
    if kinds is None:
        raise EditError(f"no preset for category {category!r}; choose one of {', '.join(CATEGORIES)}")
    for needed, builders, points in kinds:
        if needed <= names:
            spans = _spans(points)
            families = {n: Family(n, build, spans.get(n, {})) for n, build in builders.items()}
            return Preset(category, frozenset(names), families, tuple(points))
    missing = "; or ".join(f"{{{', '.join(sorted(n))}}} (missing {', '.join(sorted(n - names))})" for n, _, _ in kinds)
    raise EditError(f"this mesh is not a {category} that the preset can edit: it needs regions {missing}; "
                    f"it has {', '.join(sorted(names)) or 'none'}. Check the category, or name the edits with --edit")


def preset(category: str, names: set[str]) -> list[EditSet]:
    """The 24 edit sets of `category` for a mesh whose named regions are `names`."""
    return category_preset(category, names).edit_sets()


def _n(x) -> str:
    """A value as edit-set names show it (0.85, not 0.8500000001)."""
    return f"{_plain(x):g}"


def _plain(x) -> float:
    """A value (a float, or a tensor that a shape search differentiates) rounded for a name."""
    return round(float(x.detach()) if isinstance(x, torch.Tensor) else float(x), 4)


# --- containers -----------------------------------------------------------------------------------

def _depth_edits(names, d):
    # the outside stays as it is (else the inner bottom would carry the whole cup with it)
    outside = tuple(Preserve(name, "fixed") for name in ("wall", "bottom") if name in names)
    edits = (Offset("inner_bottom", d),) if "inner_bottom" in names else (Height("inner_wall", 1 - d),)
    return edits + outside


# The handle is left to the solver: its similarity term keeps it within 0.7 % of its shape (measured),
# where a rigid handle would fight the wall it is rooted in and fold the wall.
_CUP = {
    "radius, wall kept": lambda names, radius: EditSet(
        f"radius x{_n(radius)} wall thickness kept", (Radial("wall", radius), Radial("inner_wall", radius, shift_of="wall"))),
    "radius, wall scaled": lambda names, radius: EditSet(
        f"radius x{_n(radius)} wall thickness scaled", (Radial("wall", radius), Radial("inner_wall", radius))),
    "height": lambda names, height: EditSet(f"height x{_n(height)}", (Height("wall+inner_wall", height),)),
    "radius and height": lambda names, radius, height: EditSet(
        f"radius x{_n(radius)} height x{_n(height)}",
        (Radial("wall", radius), Radial("inner_wall", radius, shift_of="wall"), Height("wall+inner_wall", height))),
    "bulge": lambda names, amplitude: EditSet(
        f"bulge {_plain(amplitude):+g}", (Bulge("wall", amplitude), Bulge("inner_wall", amplitude, reference="wall"))),
    "depth": lambda names, depth: EditSet(f"depth {-_plain(depth):+g} of height", _depth_edits(names, depth)),
}
_CUP_POINTS = ([{"family": f, "radius": s} for s in (0.85, 0.92, 1.08, 1.15) for f in ("radius, wall kept", "radius, wall scaled")]
               + [{"family": "height", "height": h} for h in (0.8, 0.9, 1.1, 1.2)]
               + [{"family": "radius and height", "radius": r, "height": h}
                  for r, h in ((0.9, 1.15), (1.1, 0.85), (1.12, 1.12), (0.88, 0.88))]
               + [{"family": "bulge", "amplitude": a} for a in (-0.05, 0.04, 0.07, 0.1)]
               + [{"family": "depth", "depth": d} for d in (-0.04, -0.02, 0.02, 0.04)])


def _ends(names):
    return "".join(f"+{name}" for name in ("rim", "bottom") if name in names)  # the lid and base scale with the wall


def _top(names):
    return "+rim" if "rim" in names else ""


# A closed container (a can, a bottle): radius, height, both, and bulges of its wall.
_CAN = {
    "radius": lambda names, radius: EditSet(f"radius x{_n(radius)}", (Radial("wall" + _ends(names), radius),)),
    "height": lambda names, height: EditSet(f"height x{_n(height)}", (Height("wall" + _top(names), height),)),
    "radius and height": lambda names, radius, height: EditSet(
        f"radius x{_n(radius)} height x{_n(height)}", (Radial("wall" + _ends(names), radius), Height("wall" + _top(names), height))),
    "bulge": lambda names, amplitude: EditSet(f"bulge {_plain(amplitude):+g}", (Bulge("wall", amplitude),)),
}
_CAN_POINTS = ([{"family": "radius", "radius": s} for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15)]
               + [{"family": "height", "height": h} for h in (0.8, 0.9, 0.95, 1.05, 1.1, 1.2)]
               + [{"family": "radius and height", "radius": r, "height": h}
                  for r, h in ((0.9, 1.15), (1.1, 0.85), (1.12, 1.12), (0.88, 0.88), (0.95, 1.1), (1.05, 0.9))]
               + [{"family": "bulge", "amplitude": a} for a in (-0.05, -0.03, 0.03, 0.05, 0.07, 0.1)])


def _widen(s, names):
    """A plate widened s times at the rim: rim and side move out as they are (the side where a mesh
    names it; elsewhere the solver carries it), well and base stretch."""
    return tuple(Radial(region, s, shift_of="rim") for region in ("rim", "side", "well", "base") if region in names)


def _deepen(d):
    return (Offset("well", -d), Offset("base", -d))


_PLATE = {
    "widen": lambda names, scale: EditSet(f"widen x{_n(scale)}, rim kept", _widen(scale, names)),
    "deepen": lambda names, depth: EditSet(f"deepen {_n(depth)} of height", _deepen(depth) + (Preserve("rim", "fixed"),)),
    "widen and deepen": lambda names, scale, depth: EditSet(f"widen x{_n(scale)} deepen {_n(depth)}",
                                                           _widen(scale, names) + _deepen(depth)),
}
_WIDEN = (0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25)
_PLATE_POINTS = ([{"family": "widen", "scale": s} for s in _WIDEN]
                 + [{"family": "deepen", "depth": d} for d in (0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1)]
                 + [{"family": "widen and deepen", "scale": s, "depth": d}
                    for s, d in zip(_WIDEN, (0.02, 0.04, 0.06, 0.08, 0.02, 0.04, 0.06, 0.08))])

# --- gears ----------------------------------------------------------------------------------------

def _bore_kept(names):
    # a gear blank without a bore grows about its axis
    return (Preserve("bore"),) if "bore" in names else ()


def _gear_radius(names):
    return "bore" if "bore" in names else None


def _gear_all(names):
    return "teeth+body+bore" if "bore" in names else "teeth+body"


_GEAR = {
    "widen, teeth scaled": lambda names, scale: EditSet(
        f"widen x{_n(scale)} teeth scaled", (Radial("teeth+body", scale, keep_radius=_gear_radius(names)),) + _bore_kept(names)),
    # the teeth ride out on the body, each one as it is: shrinking would push them into each other
    "widen, teeth kept": lambda names, scale: EditSet(
        f"widen x{_n(scale)} teeth kept", (Radial("body", scale, keep_radius=_gear_radius(names)),
                                            Preserve("teeth", on="body"))
        + _bore_kept(names)),
    "face width": lambda names, height: EditSet(f"face width x{_n(height)}", (Height(_gear_all(names), height),)),
    "widen and face width": lambda names, scale, height: EditSet(
        f"widen x{_n(scale)} face width x{_n(height)}", (Radial("teeth+body", scale, keep_radius=_gear_radius(names)),)
        + _bore_kept(names) + (Height(_gear_all(names), height),)),
}
_GEAR_WIDEN = (0.88, 0.94, 1.06, 1.12, 1.18, 1.25)
_GEAR_POINTS = ([{"family": "widen, teeth scaled", "scale": s} for s in _GEAR_WIDEN]
                + [{"family": "widen, teeth kept", "scale": s} for s in (1.04, 1.08, 1.12, 1.16, 1.2, 1.25)]
                + [{"family": "face width", "height": h} for h in (0.7, 0.8, 0.9, 1.1, 1.25, 1.4)]
                + [{"family": "widen and face width", "scale": s, "height": h}
                   for s, h in zip(_GEAR_WIDEN, (1.2, 0.85, 1.15, 0.9, 1.1, 0.8))])

# --- fasteners ------------------------------------------------------------------------------------

_SCREW = {
    # about the shank's radius, so the head's underside narrows without reaching into the shank
    "head": lambda names, scale: EditSet(f"head x{_n(scale)}", (Radial("head", scale, keep_radius="shank"),
                                                               Preserve("thread"), Preserve("shank"))),
    "thread and shank": lambda names, scale: EditSet(f"thread and shank x{_n(scale)}", (Radial("thread+shank", scale),
                                                                                       Preserve("head"))),
    "thread, shank kept": lambda names, scale: EditSet(f"thread x{_n(scale)}, shank kept (countersunk)",
                                                       (Radial("thread", scale), Preserve("shank"), Preserve("head"))),
    "length": lambda names, length: EditSet(f"length {_plain(length):+g} of height, pitch kept",
                                            (Offset("head", length), Preserve("thread"))),
}
_SCREW_POINTS = ([{"family": "head", "scale": s} for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.2)]
                 + [{"family": f, "scale": s} for f in ("thread and shank", "thread, shank kept")
                    for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15)]
                 + [{"family": "length", "length": d} for d in (-0.1, -0.06, -0.03, 0.03, 0.06, 0.1)])

_NUT = {
    # the nut grows around its bore, which stays where it is (a rigid bore would be pulled open)
    "flats, bore kept": lambda names, scale: EditSet(f"flats x{_n(scale)}, bore kept", (Radial("flats", scale, keep_radius="bore"),
                                                                                       Preserve("bore", "fixed"))),
    "bore, flats kept": lambda names, scale: EditSet(f"bore x{_n(scale)}, flats kept", (Radial("bore", scale),
                                                                                       Preserve("flats", "fixed"))),
    "height": lambda names, height: EditSet(f"height x{_n(height)}", (Height("flats+bore", height),)),
}
_NUT_POINTS = ([{"family": "flats, bore kept", "scale": s} for s in (0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3)]
               + [{"family": "bore, flats kept", "scale": s} for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2)]
               + [{"family": "height", "height": h} for h in (0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3)])

# A round nut, a washer, a spacer: a bore inside a wider cylinder.
_RING = {
    "outside, bore kept": lambda names, scale: EditSet(f"outside x{_n(scale)}, bore kept",
                                                       (Radial("outer", scale, keep_radius="bore"), Preserve("bore", "fixed"))),
    "bore, outside kept": lambda names, scale: EditSet(f"bore x{_n(scale)}, outside kept",
                                                       (Radial("bore", scale), Preserve("outer", "fixed"))),
    "height": lambda names, height: EditSet(f"height x{_n(height)}", (Height("outer+bore", height),)),
}
_RING_POINTS = ([{"family": "outside, bore kept", "scale": s} for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2, 1.25)]
                + [{"family": "bore, outside kept", "scale": s} for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.15, 1.2)]
                + [{"family": "height", "height": h} for h in (0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3)])

# A fastener drawn without a thread (a head on a plain shank, as many CAD exports are).
_BOLT = {
    "head": lambda names, scale: EditSet(f"head x{_n(scale)}", (Radial("head", scale, keep_radius="shank"), Preserve("shank"))),
    "shank, head kept": lambda names, scale: EditSet(f"shank x{_n(scale)}, head kept", (Radial("shank", scale), Preserve("head"))),
    "length": lambda names, length: EditSet(f"length {_plain(length):+g} of height", (Offset("head", length),)),
    "head and shank": lambda names, head, shank: EditSet(f"head x{_n(head)} shank x{_n(shank)}",
                                                         (Radial("head", head, keep_radius="shank"), Radial("shank", shank))),
}
_BOLT_POINTS = ([{"family": "head", "scale": s} for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.2)]
                + [{"family": "shank, head kept", "scale": s} for s in (0.85, 0.9, 0.95, 1.05, 1.1, 1.15)]
                + [{"family": "length", "length": d} for d in (-0.1, -0.06, -0.03, 0.03, 0.06, 0.1)]
                + [{"family": "head and shank", "head": h, "shank": s}
                   for h, s in ((0.9, 0.9), (1.1, 1.1), (0.9, 1.1), (1.1, 0.9), (0.95, 1.05), (1.05, 0.95))])

# --- brackets -------------------------------------------------------------------------------------


def _plates(names):
    return "base+flange" if "flange" in names else "base"


def _kept(names):
    # a boss (the wall around a hole) moves with its hole, as it is
    return (Preserve("holes"),) + ((Preserve("bosses"),) if "bosses" in names else ())


def _taller(names, height):
    region = "flange" if "flange" in names else "base"
    # a flange grows away from the base plate, which keeps its shape
    return EditSet(f"{region} taller x{_n(height)}, holes kept",
                   (Height(region, height, keep_height="base" if region == "flange" else None),) + _kept(names))


_BRACKET = {
    "base wider": lambda names, scale: EditSet(f"base wider x{_n(scale)}, holes kept",
                                               (Stretch(_plates(names), scale, "free"),) + _kept(names)),
    # ... and stays where it is while the hole inside it grows or shrinks
    "holes": lambda names, scale: EditSet(f"holes x{_n(scale)}, base kept", (Radial("holes", scale), Preserve(_plates(names), "fixed"))
                                          + ((Preserve("bosses", "fixed"),) if "bosses" in names else ())),
    "taller": _taller,
}
_BRACKET_POINTS = ([{"family": "base wider", "scale": s} for s in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3)]
                   + [{"family": "holes", "scale": s} for s in (0.7, 0.8, 0.85, 0.9, 1.1, 1.15, 1.2, 1.3)]
                   + [{"family": "taller", "height": h} for h in (0.8, 0.85, 0.9, 0.95, 1.05, 1.1, 1.2, 1.3)])

# Per category: (region names needed, families, the preset's 24 points), the first that fits wins.
_KINDS = {
    "container": [({"wall", "inner_wall"}, _CUP, _CUP_POINTS), ({"rim", "well", "base"}, _PLATE, _PLATE_POINTS),
                  ({"wall"}, _CAN, _CAN_POINTS)],
    "gear": [({"teeth", "body"}, _GEAR, _GEAR_POINTS)],  # with a bore where it has one
    "fastener": [({"head", "shank", "thread"}, _SCREW, _SCREW_POINTS), ({"bore", "flats"}, _NUT, _NUT_POINTS),
                 ({"head", "shank"}, _BOLT, _BOLT_POINTS), ({"bore", "outer"}, _RING, _RING_POINTS)],
    "bracket": [({"base", "holes"}, _BRACKET, _BRACKET_POINTS)],
}
