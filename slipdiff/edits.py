"""The edit vocabulary: plain-data edits addressed to named regions, compiled to handles and targets.

An edit owns the vertices of a named region group ("wall", or a union "teeth+body") and maps their
rest positions to targets (torch arithmetic, so a tensor parameter carries gradients to the
targets). Edits on the same vertices compose in order (radial then height is the paper's combined edit); two edits of one kind on a
shared vertex (a shifted tooth on a scaled body) map it once, by the first. `Preserve` keeps a feature as
it is: `rigid` (it may move, never change shape: wall thickness, hole diameter, thread pitch) or
`fixed` (v* = v, the paper's zero displacement); a preserved feature wins over an edit on the
vertices they share, with a margin of free vertices (MARGIN_RINGS) so the solver has room to blend.

Names come from a built-in object's semantic labels, or, on any other mesh, from `name_regions`,
which assigns the same names to detected regions by category rules; so presets apply to both.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

from .deform import Constraints, SlipRegion
from .errors import SlipdiffError
from .fit import CylinderFit, PlaneFit, tangent_basis
from .mesh import Mesh
from .regions import Region


MARGIN_RINGS = 3  # free vertices between a preserved feature and the handles of an edit around it
BLEND_STRAIN = 0.2  # at most this strain in the margin where a carried feature and its surroundings disagree
TEETH_FROM = 0.15  # on a gear without labels, teeth start this share of the tooth height above the root circle
SNAP_DEGREES = 20  # a stretch's principal direction within this of one of its faces' directions takes that one
DISK_HOLE = 0.25  # a piece around the axis whose innermost vertex is nearer than this share of its outermost is a disc
MIN_TEETH = 6  # a gear without labels has at least this many teeth (separate pieces above the root circle)
MIN_TOOTH_HEIGHT = 0.03  # of the tip radius (gears of 100 teeth have 4.4 %; a 32-gon's facets 0.5 %)
MIN_FLATS = 4  # a nut without labels has at least this many flats about its bore
THROUGH_PROBE = 0.02  # a through hole: the axis this far (unit box) beyond each end is outside the solid
HOLE_RADIUS = 0.2  # a blind hole in a bracket is narrower than this share of the object's size (a cup's inside is not)


class EditError(SlipdiffError):
    """An edit that cannot be applied: unknown region, inverting parameters, conflicting handles."""


@dataclass(frozen=True)
class Radial:
    """Scale the radius of a region about its cylinder axis (r' = scale * r), the paper's radial edit.

    shift_of: instead of scaling, move every vertex outward by (scale - 1) times that group's radius,
    which keeps widths: an inner wall given shift_of='wall' keeps the wall thickness, a plate's rim keeps
    its lip. A disc around the axis (a plate's well) scales instead so that its edge moves that much,
    which keeps the side between a shifted rim and the disc's edge as it was.
    keep_radius: scale about that group's radius instead of the axis (r' = r_k + scale (r - r_k), and
    r' = r inside it), so a gear body widens while its bore keeps its size, and a screw head narrows
    while its underside stays clear of the shank.
    """

    region: str
    scale: float
    shift_of: str | None = None
    keep_radius: str | None = None


@dataclass(frozen=True)
class Height:
    """Stretch a region along the object's axis from its support end (h' = scale * h).

    keep_height: stretch from that group's highest point instead (h' = h_k + scale (h - h_k), and
    h' = h below it), so a bracket's flange grows while the base plate it stands on stays as it is.
    A region that hangs below that group (a flange under its base plate, standing on its end) grows
    downward instead: its part below the group's largest face stretches from the support end, and
    what lies above moves up with it, unchanged.
    """

    region: str
    scale: float
    keep_height: str | None = None


@dataclass(frozen=True)
class Offset:
    """Move a region along the object's axis by `distance` times the object's height (depth edits)."""

    region: str
    distance: float


@dataclass(frozen=True)
class Stretch:
    """Stretch a region along a direction about the centre: its 'long' or 'short' principal direction,
    the object's 'axis', or 'free': whichever principal direction the set's rigid features (preserved
    cylinders across it) leave more free length along, so that a narrower part still has room for its
    holes (a block with a bore narrows along the bore, which keeps its diameter and gets shorter)."""

    region: str
    scale: float
    direction: str = "long"


@dataclass(frozen=True)
class Bulge:
    """A smooth radial bump on a cylindrical region: amplitude (fraction of the radius of `reference`,
    default the region itself) times a Gaussian of the axial position (centre, width in [0, 1])."""

    region: str
    amplitude: float
    center: float = 0.5
    width: float = 0.15
    reference: str | None = None


@dataclass(frozen=True)
class Preserve:
    """Keep a feature as it is: mode 'rigid' (shape kept, may move) or 'fixed' (stays in place)."""

    region: str
    mode: str = "rigid"


EDIT_TYPES = {cls.__name__.lower(): cls for cls in (Radial, Height, Offset, Stretch, Bulge, Preserve)}
Edit = Radial | Height | Offset | Stretch | Bulge | Preserve


@dataclass(frozen=True)
class EditSet:
    """One variant's edits, with a name; saved and reloaded exactly through `to_dict` / `from_dict`."""

    name: str
    edits: tuple = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {"name": self.name, "edits": [{"type": type(e).__name__.lower(), **asdict(e)} for e in self.edits]}

    @staticmethod
    def from_dict(data: dict) -> "EditSet":
        return EditSet(data["name"], tuple(edit_from_dict(e) for e in data["edits"]))


def edit_from_dict(data: dict) -> Edit:
    data = dict(data)
    kind = data.pop("type", None)
    if kind not in EDIT_TYPES:
        raise EditError(f"unknown edit type {kind!r}; choose one of {', '.join(EDIT_TYPES)}")
    cls = EDIT_TYPES[kind]
    allowed = {f.name for f in fields(cls)}
    extra = set(data) - allowed
    if extra:
        raise EditError(f"{kind} edit has no parameter {', '.join(sorted(extra))}; it takes {', '.join(sorted(allowed))}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise EditError(f"{kind} edit: {exc}") from None


def parse_edit(spec: str) -> Edit:
    """Parse 'type:region:value' or 'type:key=value,key=value' (CLI --edit), e.g. 'radial:wall:1.2'."""
    kind, _, rest = spec.partition(":")
    if kind not in EDIT_TYPES:
        raise EditError(f"--edit {spec!r}: unknown edit type {kind!r}; choose one of {', '.join(EDIT_TYPES)}")
    cls = EDIT_TYPES[kind]
    names = [f.name for f in fields(cls)]
    values: dict = {}
    if "=" in rest:
        for item in rest.split(","):
            key, _, val = item.partition("=")
            values[key.strip()] = val.strip()
    else:
        values = dict(zip(names, rest.split(":")))
    types = {f.name: f.type for f in fields(cls)}
    for key, val in values.items():
        if key in types and "float" in str(types[key]):
            try:
                values[key] = float(val)
            except ValueError:
                raise EditError(f"--edit {spec!r}: {key} must be a number, got {val!r}") from None
    return edit_from_dict({"type": kind, **values})


@dataclass
class ObjectFrame:
    """The object's main axis (unit, pointing away from its support), support point and axial size."""

    axis: torch.Tensor
    origin: torch.Tensor
    height: float
    extent_radius: dict = field(default_factory=dict)  # group name -> largest distance from the axis


@dataclass
class Compiled:
    """An edit set turned into solver input: the constraint structure and this variant's targets."""

    edit_set: EditSet
    constraints: Constraints
    targets: torch.Tensor  # (H, 3) unit frame
    preserved: dict[str, torch.Tensor]  # preserved group name -> vertex ids (for quality figures)
    reference: torch.Tensor  # (N, 3) the shape each preserved vertex keeps up to a rigid motion
    # per edit (its kind and region): the vertices it edits and the largest move of their targets
    # (unit frame), to say which edit of a set that changes nothing found nothing to move
    moves: dict[str, tuple[int, float]] = field(default_factory=dict)


def name_regions(mesh: Mesh, regions: list[Region], category: str | None) -> dict[str, list[Region]]:
    """Named region groups: from semantic labels where the mesh has them, else by category rules."""
    if mesh.labels:
        groups: dict[str, list[Region]] = {}
        for r in regions:
            if r.name:
                groups.setdefault(r.name, []).append(r)
        return groups
    return _ROLE_RULES.get(category or "", lambda m, rs: {})(mesh, regions)


def object_frame(mesh: Mesh, groups: dict[str, list[Region]], regions: list[Region]) -> ObjectFrame:
    """Axis of the main cylinder (wall, shank, bore, ...), pointing away from the support plane."""
    cylinders = [r for r in regions if r.kind == "cylinder"]
    support = next((r for name in ("bottom", "base") for r in groups.get(name, []) if r.kind == "plane"), None)
    primary = next((max(cyl, key=lambda r: r.area) for name in ("wall", "shank", "thread", "bore")
                    if (cyl := [r for r in groups.get(name, []) if r.kind == "cylinder"])), None)
    if primary is not None:
        axis = primary.fit.axis.clone()
    elif support is not None:
        axis = -support.fit.normal.clone()
    elif cylinders:
        axis = max(cylinders, key=lambda r: r.area).fit.axis.clone()
    else:
        axis = max((r for r in regions if r.kind == "plane"), key=lambda r: r.area).fit.normal.clone()
    if support is not None and float(support.fit.normal @ axis) > 0:
        axis = -axis
    elif support is None:
        z = mesh.vertices @ axis
        if float(z.max() - z.mean()) < float(z.mean() - z.min()):  # heavier end down
            axis = -axis
    z = mesh.vertices @ axis
    centre = primary.fit.center if primary is not None else mesh.vertices.mean(dim=0)
    origin = centre + axis * (z.min() - centre @ axis)  # on the axis, at the support end
    radial = {}
    for name, group in groups.items():
        d = mesh.vertices[torch.cat([r.vertices for r in group])] - origin
        radial[name] = float((d - (d @ axis)[:, None] * axis).norm(dim=1).max())
    return ObjectFrame(axis, origin, float(z.max() - z.min()), radial)


def compile_edits(mesh: Mesh, regions: list[Region], groups: dict[str, list[Region]], frame: ObjectFrame,
                  edit_set: EditSet) -> Compiled:
    """Handles, targets and slippable regions for one edit set; raises EditError before any solve."""
    p = mesh.vertices
    n = len(p)
    targets = p.clone()
    owned = torch.zeros(n, dtype=torch.bool)
    fixed = torch.zeros(n, dtype=torch.bool)
    rigid: dict[str, torch.Tensor] = {}
    bulged: set[int] = set()
    stretches: list[tuple[Stretch, list[Region]]] = []
    done: dict[type, torch.Tensor] = {}
    moves: dict[str, tuple[int, float]] = {}
    for edit in edit_set.edits:
        group = _group(groups, edit.region, edit)
        ids = torch.unique(torch.cat([r.vertices for r in group]))
        if isinstance(edit, Preserve):
            if edit.mode not in ("rigid", "fixed"):
                raise EditError(f"{edit}: mode must be 'rigid' or 'fixed'")
            if edit.mode == "fixed":
                fixed[ids] = True
            else:
                rigid[edit.region] = ids
            continue
        _check(edit, group, groups, frame)
        if isinstance(edit, Stretch) and edit.direction == "free":
            edit = replace(edit, direction=_freer(edit, group, frame, p, [r for e in edit_set.edits if isinstance(e, Preserve)
                                                                          and e.mode == "rigid" for r in _group(groups, e.region, e)]))
        # each vertex once per kind of edit: where two radial edits meet (teeth on a body) the first
        # wins; edits of different kinds compose (radial, then height)
        mapped = done.setdefault(type(edit), torch.zeros(n, dtype=torch.bool))
        by_piece = isinstance(edit, Radial) and bool(edit.shift_of)
        for region, vid in _parts(group, ids[~mapped[ids]] if by_piece else ids, mesh, rigid_pieces=by_piece):
            vid = vid[~mapped[vid]]
            targets[vid] = _apply(edit, region, group, groups, frame, targets[vid], p)
            mapped[vid] = True
        moves[f"{type(edit).__name__.lower()} on {edit.region!r}"] = (len(ids), float((targets[ids] - p[ids]).detach().norm(dim=1).max()))
        if isinstance(edit, Bulge):
            bulged.update(id(r) for r in group)
        if isinstance(edit, Stretch):
            stretches.append((edit, group))
        owned[ids] = True
    preserved = dict(rigid)
    reference = p.clone()
    for name in list(rigid):
        follow = _follow_stretches(groups[name], stretches, frame, p)
        if follow is not None:
            targets[follow] = reference[follow] = _stretched(stretches, frame, p, p[follow])
            owned[follow] = True
            rigid[name] = rigid[name][~torch.isin(rigid[name], follow)]
            if len(rigid[name]) == 0:
                del rigid[name]
    # A preserved feature that an edit touches moves with it, unchanged: each connected piece (each
    # hole of a set of holes) translates by the mean displacement the edits give the vertices it
    # shares with them (a hole in a widened plate, a mug's handle); untouched pieces stay rigid.
    # A stretch (linear) moves a piece by its value at the piece's centre rather than at the shared
    # vertices: a boss standing on one end of its footprint would otherwise lag behind the part
    # around it, and the faces between them fold.
    # Where the piece then disagrees with the edit at the shared vertices, the edit lets go of a
    # margin wide enough (`_blend_rings`) that the free vertices in it are strained by BLEND_STRAIN at most.
    carried = torch.zeros(n, dtype=torch.bool)
    margins: list[tuple[torch.Tensor, int]] = []
    rigid_pieces = [piece for ids in rigid.values() for piece in pieces(mesh, ids)]
    for piece in rigid_pieces:
        shared = piece[owned[piece]]
        if len(shared):
            move = (targets[shared] - p[shared]).mean(dim=0)
            if stretches:
                ends = torch.stack([p[shared].mean(dim=0), p[piece].mean(dim=0)])
                along = _stretched(stretches, frame, p, ends) - ends
                lag = along[1] - along[0]
                move = move + lag
                margins.append((piece, _blend_rings(mesh, float(lag.norm()))))
            targets[piece] = p[piece] + move
            carried[piece] = True
    # where an edit moves part of a fixed region (a hole that grows in a plate that stays), the edit
    # wins, and the fixed region lets go of a margin around it, which slides in its own surface
    moved = fixed & owned
    if bool(moved.any()):
        fixed &= ~_grow_ring(mesh, moved, MARGIN_RINGS)
    keep = torch.zeros(n, dtype=torch.bool)
    for ids in rigid.values():
        keep[ids] = True
    keep |= fixed
    if bool((keep & owned).any()):
        owned &= ~_grow_ring(mesh, keep, MARGIN_RINGS)  # preserved features win, with a margin to blend in
    for piece, rings in margins:
        if rings > MARGIN_RINGS:
            mask = torch.zeros(n, dtype=torch.bool)
            mask[piece] = True
            owned &= ~_grow_ring(mesh, mask, rings)
    handles_mask = owned | fixed | carried
    targets[fixed] = p[fixed]
    if rigid:
        both = [k for k, ids in rigid.items() if bool(fixed[ids].any())]
        if both:
            raise EditError(f"{edit_set.name}: region(s) {', '.join(both)} are preserved both rigid and fixed; choose one")
    handles = torch.nonzero(handles_mask).squeeze(1)
    if len(handles) == 0:
        raise EditError(f"{edit_set.name}: the edits leave no handle vertex; add an edit or a fixed region")
    slip = []
    for r in regions:
        if r.kind == "other" or id(r) in bulged or bool(handles_mask[r.vertices].all()):
            continue
        if any(bool(torch.isin(r.vertices, ids).float().mean() > 0.5) for ids in rigid.values()):
            continue  # inside a preserved feature: the rigid term keeps it
        if bool(handles_mask[r.vertices].all()):
            continue
        direction = r.fit.axis if isinstance(r.fit, CylinderFit) else r.fit.normal if isinstance(r.fit, PlaneFit) else None
        slip.append(SlipRegion("support" if _supports(r, frame) else r.kind, r.vertices, direction))
    slip += [SlipRegion("rigid", piece) for piece in rigid_pieces if not bool(carried[piece].all())]
    return Compiled(edit_set, Constraints(handles, slip), targets[handles], preserved, reference, moves)


def _follow_stretches(group: list[Region], stretches, frame: ObjectFrame, rest: torch.Tensor) -> torch.Tensor | None:
    """Vertices of the preserved cylinders in `group` that lie along a stretch's direction (a bore
    through a block that gets longer): such a stretch keeps their diameter, so they follow it and
    lengthen with the part; held rigid they would stick out of it or sink into it."""
    directions = [_stretch_direction(edit, g, frame, rest) for edit, g in stretches]
    along = [r.vertices for r in group if isinstance(r.fit, CylinderFit)
             and any(abs(float(r.fit.axis @ d)) > 0.99 for d in directions)]
    return torch.unique(torch.cat(along)) if along else None


def _stretched(stretches, frame: ObjectFrame, rest: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """x mapped by every stretch edit of a set, in order."""
    for edit, group in stretches:
        x = _apply(edit, None, group, {}, frame, x, rest)
    return x


def _supports(region: Region, frame: ObjectFrame) -> bool:
    """A plane the object stands on: facing down the axis at its support end. The solver keeps it in
    place (its points slide in it), so no variant lifts off or tilts on the table."""
    if not isinstance(region.fit, PlaneFit) or float(region.fit.normal @ frame.axis) > -0.99:
        return False
    return abs(float((region.fit.point - frame.origin) @ frame.axis)) < 1e-3


def _group(groups, name, edit) -> list[Region]:
    """The regions an edit addresses: a name, or names joined by '+' (one map over their union)."""
    out: list[Region] = []
    for part in name.split("+"):
        if part not in groups or not groups[part]:
            raise EditError(f"{type(edit).__name__}({name!r}): no region named {part!r} on this mesh; "
                            f"named regions: {', '.join(sorted(groups)) or 'none'}")
        out += [r for r in groups[part] if all(r is not o for o in out)]
    return out


def _parts(group: list[Region], ids: torch.Tensor | None, mesh: Mesh | None = None, rigid_pieces: bool = False):
    """How an edit walks a group: cylinder by cylinder when the group is only cylinders (holes, a
    wall, a bore, each about its own axis); connected piece by piece for a radial shift of anything
    else (each gear tooth, apart from where the body already moved it, goes out along its own
    direction, unchanged); else all at once."""
    if all(isinstance(r.fit, CylinderFit) for r in group):
        return [(r, r.vertices) for r in sorted(group, key=lambda r: -r.area)]
    if rigid_pieces and mesh is not None:
        return [(None, piece) for piece in pieces(mesh, ids)]
    return [(None, ids)]


def pieces(mesh: Mesh, ids: torch.Tensor) -> list[torch.Tensor]:
    """Connected components of the vertex set `ids` along mesh edges."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    inside = torch.zeros(mesh.num_vertices, dtype=torch.bool)
    inside[ids] = True
    e = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = e[inside[e].all(dim=1)].numpy()
    n = mesh.num_vertices
    _, label = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    label = torch.from_numpy(label)[ids]
    return [ids[label == k] for k in torch.unique(label)]


def _cylinder_of(region: Region | None, group: list[Region], frame: ObjectFrame):
    """(centre, axis, radius) a radial edit uses: the cylinder itself, the group's dominant cylinder
    (over half its area), or the object's axis."""
    if region is not None and isinstance(region.fit, CylinderFit):
        return region.fit.center, region.fit.axis, region.fit.radius
    cyl = [r for r in group if isinstance(r.fit, CylinderFit)]
    if cyl:
        big = max(cyl, key=lambda r: r.area)
        if big.area > 0.5 * sum(r.area for r in group):
            return big.fit.center, big.fit.axis, big.fit.radius
    return frame.origin, frame.axis, None


def _radius_of(groups, name, frame) -> float:
    """Radius of a group's largest cylinder, else its largest distance from the object's axis."""
    group = groups.get(name) or []
    if not group:
        raise EditError(f"no region named {name!r} to take a radius from; named regions: {', '.join(sorted(groups))}")
    cyl = [r for r in group if isinstance(r.fit, CylinderFit)]
    if cyl:
        return max(cyl, key=lambda r: r.area).fit.radius
    return float(frame.extent_radius[name])


def _num(x) -> float:
    """A parameter's value, also when it is a tensor that carries gradients."""
    return float(x.detach()) if isinstance(x, torch.Tensor) else float(x)


def _check(edit, group, groups, frame) -> None:
    """Refuse parameters that would invert or collapse a region, naming the edit."""
    if isinstance(edit, (Radial, Height, Stretch)) and not _num(edit.scale) > 0:
        raise EditError(f"{edit}: scale must be > 0 (a radius, height or width <= 0 inverts the shape)")
    if isinstance(edit, Radial) and edit.shift_of:
        r_ref = _radius_of(groups, edit.shift_of, frame)
        for region, _ in _parts(group, None):
            c, a, r = _cylinder_of(region, group, frame)
            r = frame.extent_radius.get(edit.region) if r is None else r
            if r is not None and r + (_num(edit.scale) - 1) * r_ref <= 0:
                raise EditError(f"{edit}: shifting {edit.region} by {(_num(edit.scale) - 1) * r_ref:.3g} collapses its radius {r:.3g}")
    if isinstance(edit, Offset) and abs(_num(edit.distance)) >= 0.5:
        raise EditError(f"{edit}: |distance| must be below 0.5 of the object's height")
    if isinstance(edit, Stretch) and edit.direction not in ("long", "short", "axis", "free"):
        raise EditError(f"{edit}: direction must be 'long', 'short', 'axis' or 'free'")
    if isinstance(edit, Bulge):
        if not (0 < edit.width <= 1 and 0 <= edit.center <= 1):
            raise EditError(f"{edit}: center must be in [0, 1] and width in (0, 1]")
        wall = _wall_thickness(group, groups)
        r_ref = _radius_of(groups, edit.reference or edit.region, frame)
        if wall is not None and -_num(edit.amplitude) * r_ref >= wall:
            raise EditError(f"{edit}: an inward bulge of {-_num(edit.amplitude) * r_ref:.3g} is larger than the wall ({wall:.3g})")
        if _num(edit.amplitude) <= -1:
            raise EditError(f"{edit}: amplitude <= -1 collapses the region")


def _wall_thickness(group, groups) -> float | None:
    """Radial distance from the group's cylinder to the nearest coaxial inward cylinder, if any."""
    outer = [r for r in group if isinstance(r.fit, CylinderFit) and not r.inward]
    inner = [r for rs in groups.values() for r in rs if isinstance(r.fit, CylinderFit) and r.inward]
    gaps = [o.fit.radius - i.fit.radius for o in outer for i in inner
            if abs(float(o.fit.axis @ i.fit.axis)) > 0.99 and i.fit.radius < o.fit.radius]
    return min(gaps) if gaps else None


def _apply(edit, region, group, groups, frame, x: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """Map the current targets x (n, 3) of one region of the group by `edit`."""
    a, origin = frame.axis.to(x), frame.origin.to(x)
    if isinstance(edit, Height):
        h = (x - origin) @ a
        if not edit.keep_height:
            return x + (edit.scale - 1) * h[:, None] * a
        kept = _group(groups, edit.keep_height, edit)
        top = float(((rest[torch.cat([r.vertices for r in kept])] - origin) @ a).max())
        own = (rest[torch.unique(torch.cat([r.vertices for r in group]))] - origin) @ a
        if float(own.max()) > top + 1e-9:  # the region rises above the kept group: it grows upward from its top
            return x + (edit.scale - 1) * (h - top).clamp_min(0)[:, None] * a
        # it hangs below it (a flange under its base plate, the part standing on the flange's end):
        # what lies below the kept group's main face stretches, and everything above moves up with it
        below = float(((rest[max(kept, key=lambda r: r.area).vertices] - origin) @ a).min())
        return x + (edit.scale - 1) * (h.clamp_max(below) - float(own.min()))[:, None] * a
    if isinstance(edit, Offset):
        return x + edit.distance * frame.height * a
    if isinstance(edit, Stretch):
        d = _stretch_direction(edit, group, frame, rest).to(x)
        return x + (edit.scale - 1) * (x @ d)[:, None] * d
    c, axis, _ = _cylinder_of(region, group, frame)
    c, axis = c.to(x), axis.to(x)
    d = x - c
    along = (d @ axis)[:, None] * axis
    radial = d - along
    unit = radial / radial.norm(dim=1, keepdim=True).clamp_min(1e-12)
    if isinstance(edit, Radial):
        r_keep = _radius_of(groups, edit.keep_radius, frame) if edit.keep_radius else 0.0
        if edit.shift_of:
            shift = (edit.scale - 1) * (_radius_of(groups, edit.shift_of, frame) - r_keep)
            r = radial.norm(dim=1, keepdim=True)
            mid = radial.mean(dim=0, keepdim=True)
            if region is None and mid.norm() > 0.5 * r.mean():
                # a piece off the axis (a gear tooth) moves as one, along the direction of its centre
                unit = (mid / mid.norm().clamp_min(1e-12)).expand_as(radial)
            elif region is None and r.min() < DISK_HOLE * r.max():
                # a disc (a plate's well) cannot keep its width: it scales so that its edge shifts
                return x + shift * r / r.max() * unit
            # else (a wall, a plate's rim around the axis) every vertex moves outward, keeping widths
            return x + shift * unit
        r = radial.norm(dim=1, keepdim=True)
        return c + along + (r + (edit.scale - 1) * (r - r_keep).clamp_min(0)) * unit
    # Bulge: Gaussian of the normalised axial position within the region
    z = d @ axis
    t = (z - z.min()) / (z.max() - z.min()).clamp_min(1e-12)
    r_ref = _radius_of(groups, edit.reference or edit.region, frame)
    bump = edit.amplitude * r_ref * torch.exp(-0.5 * ((t - edit.center) / edit.width) ** 2)
    return x + bump[:, None] * unit


def _stretch_direction(edit: Stretch, group: list[Region], frame: ObjectFrame, rest: torch.Tensor) -> torch.Tensor:
    """The direction a stretch maps along: the object's axis, or the group's principal direction
    snapped to the nearest direction of its own faces (a plane's normal or its cross with the axis, a
    cylinder's axis) within SNAP_DEGREES. Unsnapped, an uneven group (a base plate and one side face)
    tilts the direction by a few degrees, and the stretch then shears the part."""
    a = frame.axis
    if edit.direction == "axis":
        return a
    d = _principal(rest[torch.unique(torch.cat([r.vertices for r in group]))], a, edit.direction)
    candidates = []
    for r in group:
        n = r.fit.normal if isinstance(r.fit, PlaneFit) else r.fit.axis if isinstance(r.fit, CylinderFit) else None
        if n is not None:
            candidates += [n - (n @ a) * a, torch.linalg.cross(a, n)]
    candidates = [c / c.norm() for c in candidates if float(c.norm()) > 0.5]
    best = max(candidates, key=lambda c: abs(float(c @ d)), default=None)
    if best is None or abs(float(best @ d)) < np.cos(np.radians(SNAP_DEGREES)):
        return d
    return best * torch.sign(best @ d)


def _freer(edit: Stretch, group: list[Region], frame: ObjectFrame, rest: torch.Tensor, rigid: list[Region]) -> str:
    """'long' or 'short': the one along which more of the group's length is free of rigid cylinders
    lying across it (those along it follow the stretch)."""
    def free(which):
        d = _stretch_direction(replace(edit, direction=which), group, frame, rest)
        t = rest[torch.unique(torch.cat([r.vertices for r in group]))] @ d
        spans = sorted((float((rest[r.vertices] @ d).min()), float((rest[r.vertices] @ d).max())) for r in rigid
                       if isinstance(r.fit, CylinderFit) and abs(float(r.fit.axis @ d)) <= 0.99)
        covered, end = 0.0, -np.inf
        for lo, hi in spans:
            covered += max(0.0, hi - max(lo, end))
            end = max(end, hi)
        return float(t.max() - t.min()) - covered
    return "long" if free("long") >= free("short") else "short"


def _principal(points: torch.Tensor, axis: torch.Tensor, which: str) -> torch.Tensor:
    """Largest ('long') or smallest ('short') principal direction of points, perpendicular to axis."""
    d = points - points.mean(dim=0)
    d = d - (d @ axis)[:, None] * axis
    _, vecs = torch.linalg.eigh(d.T @ d)
    return vecs[:, 2] if which == "long" else vecs[:, 1]


def _blend_rings(mesh: Mesh, gap: float) -> int:
    """Rings of free vertices over which a preserved piece `gap` away from where an edit would put
    its surroundings blends in with strain BLEND_STRAIN at most (MARGIN_RINGS at least)."""
    e = mesh.vertices[mesh.faces[:, [0, 1, 2]]] - mesh.vertices[mesh.faces[:, [1, 2, 0]]]
    return max(MARGIN_RINGS, int(np.ceil(gap / (BLEND_STRAIN * float(e.norm(dim=-1).mean())))))


def _grow_ring(mesh: Mesh, mask: torch.Tensor, rings: int) -> torch.Tensor:
    """mask plus its neighbours up to `rings` edges away."""
    out = mask.clone()
    for _ in range(rings):
        touched = out[mesh.faces].any(dim=1)
        out[mesh.faces[touched].reshape(-1)] = True
    return out


def _axis_rules(mesh, regions):
    cyl = sorted((r for r in regions if r.kind == "cylinder"), key=lambda r: -r.area)
    planes = sorted((r for r in regions if r.kind == "plane"), key=lambda r: -r.area)
    return cyl, planes


def _coaxial(outer: Region, inner: Region) -> bool:
    """outer is a wider cylinder about the same axis as inner (the wall around a hole)."""
    a = inner.fit.axis
    d = outer.fit.center - inner.fit.center
    off_axis = float((d - (d @ a) * a).norm())
    return abs(float(outer.fit.axis @ a)) > 0.99 and outer.fit.radius > inner.fit.radius and off_axis < 0.1 * outer.fit.radius


def _perpendicular_planes(planes, axis, tol=0.99):
    return [p for p in planes if abs(float(p.fit.normal @ axis)) > tol]


def _container_roles(mesh, regions):
    cyl, planes = _axis_rules(mesh, regions)
    outer = [r for r in cyl if not r.inward]
    if not outer:
        return {}
    wall = outer[0]
    a = wall.fit.axis
    groups = {"wall": [wall]}
    # the inside of a cup spans most of its height; a closed can's recessed lid or base does not
    inner = [r for r in cyl if r.inward and abs(float(r.fit.axis @ a)) > 0.99 and r.fit.height > 0.5 * wall.fit.height]
    if inner:
        groups["inner_wall"] = [inner[0]]
    ends = _perpendicular_planes(planes, a)
    if ends:
        z = [float(p.fit.point @ a) for p in ends]
        lo, hi = min(z), max(z)
        groups["bottom"] = [p for p, zz in zip(ends, z) if zz == lo]
        groups["rim"] = [p for p, zz in zip(ends, z) if zz == hi and zz != lo]
        if inner:
            mid = [p for p, zz in zip(ends, z) if lo < zz < hi]
            if mid:
                groups["inner_bottom"] = [max(mid, key=lambda p: p.area)]
    return {k: v for k, v in groups.items() if v}


def _gear_roles(mesh, regions):
    """Bore, body and teeth, the way a built-in gear labels them: the teeth are what lies more than
    TEETH_FROM of the tooth height above the root circle, so each tooth is a piece of its own and
    moves as one in a 'teeth kept' edit; the rest is the body. The root circle is the least radius of
    the outer boundary of the gear's largest face. Where that gives no set of teeth (a bevel gear,
    whose root is a cone), root and tip are taken per slice along the axis (`_teeth_by_slices`)."""
    cyl, planes = _axis_rules(mesh, regions)
    bores = [r for r in cyl if r.inward]
    faces = _perpendicular_planes(planes, bores[0].fit.axis)[:2] if bores else []
    if not faces:
        return {}
    bore = bores[0]
    d = mesh.vertices - bore.fit.center
    z = d @ bore.fit.axis
    radial = d - z[:, None] * bore.fit.axis
    r = radial.norm(dim=1)
    outline = _outer_boundary(mesh, faces[0], r)
    root, tip = float(r[outline].min()), float(r.max())
    by_circle = (r > root + TEETH_FROM * (tip - root), root) if tip - root >= MIN_TOOTH_HEIGHT * tip else None
    for candidate in (by_circle, _teeth_by_slices(bore, z, radial, r)):
        if candidate is not None and _are_teeth(mesh, *candidate, r):
            teeth = candidate[0]
            break
    else:
        teeth = torch.zeros_like(r, dtype=torch.bool)
    body = ~teeth
    body[bore.vertices] = False
    groups = {"bore": [bore], "body": [_vertex_region(mesh, body)]}
    if teeth.any():
        groups["teeth"] = [_vertex_region(mesh, teeth)]
    return groups


def _are_teeth(mesh: Mesh, teeth: torch.Tensor, root: float, r: torch.Tensor) -> bool:
    """At least MIN_TEETH pieces, nearly every one reaching the tip circle (a cup's outside with its
    handle is no set of teeth: only the handle reaches that far)."""
    tip = float(r.max())
    tips = [bool((r[piece] > tip - 0.1 * (tip - root)).any()) for piece in pieces(mesh, torch.nonzero(teeth).squeeze(1))]
    return sum(tips) >= MIN_TEETH and sum(tips) >= 0.8 * len(tips)


def _teeth_by_slices(bore: Region, z: torch.Tensor, radial: torch.Tensor, r: torch.Tensor,
                     slices: int = 16, phases: int = 8) -> tuple[torch.Tensor, float] | None:
    """Teeth of a gear whose root radius changes along the axis (a bevel gear). The tooth count N is
    the strongest angular frequency of the outermost vertices; then, per slice along the axis, root
    and tip are the least and largest outer radius over the tooth's phase (all N teeth pooled into
    `phases` bins, so that no bin is empty), and the teeth are what lies TEETH_FROM of the slice's
    tooth height above its root. Returns the teeth and the least root, or None where no slice has
    teeth as high as MIN_TOOTH_HEIGHT."""
    basis = tangent_basis(bore.fit.axis)
    theta = torch.atan2(radial @ basis[:, 1], radial @ basis[:, 0])
    outer = theta[r > 0.9 * r.max()].to(torch.complex128)
    counts = torch.arange(MIN_TEETH, 121)
    n = int(counts[torch.exp(1j * counts[:, None] * outer[None]).mean(1).abs().argmax()])
    zs = ((z - z.min()) / (z.max() - z.min()) * slices).long().clamp(max=slices - 1)
    phase = ((theta * n / (2 * math.pi)) % 1.0 * phases).long().clamp(max=phases - 1)
    envelope = torch.full((slices * phases,), -1.0, dtype=r.dtype).scatter_reduce(0, zs * phases + phase, r, "amax")
    envelope = envelope.view(slices, phases)
    root, tip = envelope.min(1).values, envelope.max(1).values
    toothed = (envelope >= 0).all(1) & (tip - root >= MIN_TOOTH_HEIGHT * float(r.max()))
    if not toothed.any():
        return None
    return toothed[zs] & (r > (root + TEETH_FROM * (tip - root))[zs]), float(root[toothed].min())


def _outer_boundary(mesh: Mesh, region: Region, r: torch.Tensor) -> torch.Tensor:
    """Vertex ids of the boundary loop of a planar region that reaches farthest from the axis (radii r)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces[region.faces]
    edges = torch.sort(torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), dim=1).values
    unique, count = torch.unique(edges, dim=0, return_counts=True)
    boundary = unique[count == 1].numpy()
    n = mesh.num_vertices
    _, label = connected_components(sp.coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n)),
                                    directed=False)
    ids = np.unique(boundary)
    far = ids[int(np.argmax(r[ids].numpy()))]
    return torch.from_numpy(ids[label[ids] == label[far]])


def _vertex_region(mesh: Mesh, inside: torch.Tensor) -> Region:
    """An `other` region made of the vertices in the mask `inside` (and the faces among them)."""
    faces = torch.nonzero(inside[mesh.faces].all(dim=1)).squeeze(1)
    t = mesh.vertices[mesh.faces[faces]]
    area = float(torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0], dim=1).norm(dim=1).sum() / 2)
    return Region("other", faces, torch.nonzero(inside).squeeze(1), None, 0.0, area)


def _fastener_roles(mesh, regions):
    cyl, planes = _axis_rules(mesh, regions)
    groups = {}
    inward = [r for r in cyl if r.inward]
    bores = [r for r in inward if _through(mesh, r)]
    if inward and not bores:  # a blind bore: a cup, no fastener
        return {}
    if bores:  # a nut
        bore = bores[0]
        groups["bore"] = [bore]
        flats = [p for p in planes if abs(float(p.fit.normal @ bore.fit.axis)) < 0.01]
        if len(flats) >= MIN_FLATS:
            groups["flats"] = flats
        else:  # a round nut, a washer, a spacer: a wider cylinder about the bore
            groups["outer"] = [r for r in cyl if not r.inward and _coaxial(r, bore)][:1]
        return {k: v for k, v in groups.items() if v}
    if cyl:  # a screw: shank, thread (unexplained surface around the axis), head (the far end)
        shank = cyl[0]
        groups["shank"] = [shank]
        a = shank.fit.axis
        others = [r for r in regions if r.kind == "other"]
        if others:
            groups["thread"] = others
        caps = _perpendicular_planes(planes, a)
        if caps:
            z = [float(p.fit.point @ a) for p in caps]
            far = max(z) if abs(max(z) - float(shank.fit.center @ a)) > abs(min(z) - float(shank.fit.center @ a)) else min(z)
            groups["head"] = [p for p in planes if abs(float(p.fit.normal @ a)) < 0.99 or float(p.fit.point @ a) == far]
    return {k: v for k, v in groups.items() if v}


def _through(mesh: Mesh, hole: Region) -> bool:
    """Whether an inward cylinder is open at both ends: its axis just beyond each end lies outside the solid."""
    import igl

    a, c = hole.fit.axis, hole.fit.center
    z = (mesh.vertices[hole.vertices] - c) @ a
    ends = torch.stack([c + a * (z.min() - THROUGH_PROBE), c + a * (z.max() + THROUGH_PROBE)])
    w = igl.fast_winding_number(mesh.vertices.numpy(), mesh.faces.numpy(), ends.numpy())
    return bool((np.abs(w) < 0.5).all())


def _bracket_roles(mesh, regions):
    cyl, planes = _axis_rules(mesh, regions)
    # a hole goes through, or is narrow (a cup's inside, closed by its bottom and wide, is none)
    size = float((mesh.vertices.amax(0) - mesh.vertices.amin(0)).max())
    groups = {"holes": [r for r in cyl if r.inward and (r.fit.radius <= HOLE_RADIUS * size or _through(mesh, r))]}
    groups["bosses"] = [r for r in cyl if not r.inward and any(_coaxial(r, h) for h in groups["holes"])]
    if planes:
        # a plate is every face parallel to its largest one (both sides, steps), the way the built-in
        # bracket labels them: one face alone is a poor handle, and the faces beside it fold
        base = planes[0]
        groups["base"] = [p for p in planes if abs(float(p.fit.normal @ base.fit.normal)) > 0.99]
        flange = [p for p in planes if abs(float(p.fit.normal @ base.fit.normal)) < 0.1]
        if flange:
            groups["flange"] = [p for p in flange if abs(float(p.fit.normal @ flange[0].fit.normal)) > 0.99]
    return {k: v for k, v in groups.items() if v}


_ROLE_RULES = {"container": _container_roles, "gear": _gear_roles, "fastener": _fastener_roles, "bracket": _bracket_roles}
