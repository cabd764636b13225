"""The edit vocabulary: plain-data edits addressed to named regions, compiled to handles and targets.

Each edit type is one class: its fields are its parameters, and it owns its validation (`check`),
the vertices it pins (`handles`) and its targets (`apply`, torch arithmetic on the rest positions,
so a tensor parameter carries gradients to the targets). `compile_edits` composes a set of them with
no case per type: edits on the same vertices compose in order (radial then height is the paper's
combined edit), and two edits of one type on a shared vertex (where a plate's rim meets its side) map
it once, by the first. `Preserve` keeps a feature as it is: `rigid` (it may move, never change shape: wall
thickness, hole diameter, thread pitch, a gear's teeth riding out on a wider body) or `fixed` (v* = v,
the paper's zero displacement); a preserved feature wins over an edit on the vertices they share
(and, standing `on` a group, beside it), with a margin of free vertices (MARGIN_RINGS) so the solver
has room to blend.

A new edit type subclasses `MapEdit`, writes `apply` (and `check` where parameters can invert the
shape) and is registered with `register_edit`; it is then parsed from `--edit`, saved in edit sets
and compiled like the built-in ones (docs/method.md, "Adding an edit type").

Region names come from `roles.name_regions`: a built-in object's labels, or category rules.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import ClassVar

import numpy as np
import torch

from .deform import Constraints, SlipRegion
from .errors import SlipdiffError
from .fit import CylinderFit, PlaneFit
from .mesh import Mesh
from .regions import Region, dominant_cylinder
from .roles import ObjectFrame

MARGIN_RINGS = 3  # free vertices between a preserved feature and the handles of an edit around it
BLEND_STRAIN = 0.2  # at most this strain in the margin where a carried feature and its surroundings disagree
SNAP_DEGREES = 20  # a stretch's principal direction within this of one of its faces' directions takes that one
HANDLE_MODES = ("dense", "sections")
SUPPORT_LIFT = 1e-3  # an edit that moves the plane the object stands on farther than this off itself frees it
HEIGHT_SECTIONS = 3  # a height edit in 'sections' mode also pins this many cross-sections inside each surface
DISK_HOLE = 0.25  # a piece around the axis whose innermost vertex is nearer than this share of its outermost is a disc


class EditError(SlipdiffError):
    """An edit that cannot be applied: unknown region, inverting parameters, conflicting handles."""


@dataclass
class EditContext:
    """What an edit reads besides its parameters: the mesh (rest positions), the named region groups,
    the object's frame, and the regions the set keeps rigid."""

    mesh: Mesh
    groups: dict[str, list[Region]]
    frame: ObjectFrame
    rigid: list[Region] = field(default_factory=list)
    handles: str = "dense"  # which vertices edits pin: see `compile_edits`

    @property
    def rest(self) -> torch.Tensor:
        return self.mesh.vertices

    def group(self, name: str, edit) -> list[Region]:
        """The regions an edit addresses: a name, or names joined by '+' (one map over their union)."""
        out: list[Region] = []
        for part in name.split("+"):
            if part not in self.groups or not self.groups[part]:
                raise EditError(f"{type(edit).__name__}({name!r}): no region named {part!r} on this mesh; "
                                f"named regions: {', '.join(sorted(self.groups)) or 'none'}")
            out += [r for r in self.groups[part] if all(r is not o for o in out)]
        return out

    def radius_of(self, name: str) -> float:
        """Radius of a group's dominant cylinder (`regions.dominant_cylinder`), else its largest distance from the
        object's axis (a gear body's: a strip of tooth flank in it is no radius of the body)."""
        group = self.groups.get(name) or []
        if not group:
            raise EditError(f"no region named {name!r} to take a radius from; named regions: {', '.join(sorted(self.groups))}")
        cylinder = dominant_cylinder(group)
        return float(self.frame.extent_radius[name]) if cylinder is None else cylinder.fit.radius


EDIT_TYPES: dict[str, type] = {}


def register_edit(cls: type) -> type:
    """Make an edit type known by its lower-case class name (to `--edit`, `EditSet.from_dict`)."""
    EDIT_TYPES[cls.__name__.lower()] = cls
    return cls


@dataclass(frozen=True)
class Edit:
    """An edit addressed to a region group by name ('wall', or a union 'teeth+body')."""

    region: str

    def check(self, ctx: EditContext, group: list[Region]) -> None:
        """Raise EditError, naming the edit, for parameters that would invert or collapse the shape."""


@dataclass(frozen=True)
class MapEdit(Edit):
    """An edit that maps its group's vertices to targets. Subclasses write `apply`; the rest are
    defaults a type overrides where it differs."""

    reshapes: ClassVar[bool] = False  # its regions leave their kind (a bulged cylinder): the solver does not hold them to it

    def handles(self, ctx: EditContext, group: list[Region]) -> torch.Tensor:
        """The vertex ids whose targets the solver pins: the whole group ('dense'), or, with
        ctx.handles 'sections' and an edit that keeps its regions' kinds, each plane's, cylinder's
        and sphere's boundary (a wall's end rings, where it meets its neighbours) and every vertex of
        the rest; the solver then finds the inside, each region held to its kind and free to slide."""
        vertices = torch.unique(torch.cat([r.vertices for r in group]))
        if ctx.handles == "dense" or self.reshapes:
            return vertices
        # a region cut at a label ends where its whole surface ends, within the group: an edit of both
        # labels is not pinned along the cut
        inside = _mask(ctx.mesh.num_vertices, vertices)
        wholes = {id(r.whole or r): r.whole or r for r in group}.values()
        ends = [r.vertices if r.kind == "other" else
                ctx.mesh.boundary_edges(r.faces[inside[ctx.mesh.faces[r.faces]].any(dim=1)]).reshape(-1) for r in wholes]
        ends = torch.unique(torch.cat(ends))
        return ends[inside[ends]]

    def parts(self, ctx: EditContext, group: list[Region], ids: torch.Tensor) -> list[tuple[Region | None, torch.Tensor]]:
        """How the map walks the group's not yet mapped vertices `ids`: (region or None, vertex ids) pairs."""
        return _parts(group, ids)

    def apply(self, ctx: EditContext, region: Region | None, group: list[Region], x: torch.Tensor) -> torch.Tensor:
        """The targets of the vertices at x (n, 3) of one part of the group (unit frame)."""
        raise NotImplementedError

    def linear_direction(self, ctx: EditContext, group: list[Region]) -> torch.Tensor | None:
        """For a map linear along one direction (a stretch), that direction: a preserved cylinder along it
        follows the map, and a preserved piece it touches moves with the map's value at the piece's centre."""
        return None

    def kept_width(self) -> tuple[str, str] | None:
        """(outer, inner) groups whose distance the edit keeps (a wall's thickness), for the quality figures."""
        return None


def _positive_scale(edit) -> None:
    if not _num(edit.scale) > 0:
        raise EditError(f"{edit}: scale must be > 0 (a radius, height or width <= 0 inverts the shape)")


@register_edit
@dataclass(frozen=True)
class Radial(MapEdit):
    """Scale the radius of a region about its cylinder axis (r' = scale * r), the paper's radial edit.

    shift_of: instead of scaling, move every vertex outward by (scale - 1) times that group's radius,
    which keeps widths: an inner wall given shift_of='wall' keeps the wall thickness, a plate's rim keeps
    its lip. A disc around the axis (a plate's well) scales instead so that its edge moves that much,
    which keeps the side between a shifted rim and the disc's edge as it was.
    keep_radius: scale about that group's radius instead of the axis (r' = r_k + scale (r - r_k), and
    r' = r inside it), so a gear body widens while its bore keeps its size, and a screw head narrows
    while its underside stays clear of the shank.
    """

    scale: float
    shift_of: str | None = None
    keep_radius: str | None = None

    def check(self, ctx, group):
        _positive_scale(self)
        if not self.shift_of:
            return
        r_ref = ctx.radius_of(self.shift_of)
        for region, _ in _parts(group, None):
            r = _cylinder_of(region, group, ctx.frame)[2]
            r = ctx.frame.extent_radius.get(self.region) if r is None else r
            if r is not None and r + (_num(self.scale) - 1) * r_ref <= 0:
                raise EditError(f"{self}: shifting {self.region} by {(_num(self.scale) - 1) * r_ref:.3g} collapses its radius {r:.3g}")

    def parts(self, ctx, group, ids):
        # a shift walks connected pieces: a plate's well (a disc) scales, its rim and side shift
        return _parts(group, ids, ctx.mesh if self.shift_of else None)

    def apply(self, ctx, region, group, x):
        c, _, along, radial, unit = _about_axis(region, group, ctx.frame, x)
        r_keep = ctx.radius_of(self.keep_radius) if self.keep_radius else 0.0
        r = radial.norm(dim=1, keepdim=True)
        if not self.shift_of:
            return c + along + (r + (self.scale - 1) * (r - r_keep).clamp_min(0)) * unit
        shift = (self.scale - 1) * (ctx.radius_of(self.shift_of) - r_keep)
        if region is None and r.min() < DISK_HOLE * r.max():
            # a disc (a plate's well) cannot keep its width: it scales so that its edge shifts
            return x + shift * r / r.max() * unit
        # else (a wall, a plate's rim around the axis) every vertex moves outward, keeping widths
        return x + shift * unit

    def kept_width(self):
        return (self.shift_of, self.region) if self.shift_of else None


@register_edit
@dataclass(frozen=True)
class Height(MapEdit):
    """Stretch a region along the object's axis from its support end (h' = scale * h).

    keep_height: stretch from that group's highest point instead (h' = h_k + scale (h - h_k), and
    h' = h below it), so a bracket's flange grows while the base plate it stands on stays as it is.
    A region that hangs below that group (a flange under its base plate, standing on its end) grows
    downward instead: its part below the group's largest face stretches from the support end, and
    what lies above moves up with it, unchanged.
    """

    scale: float
    keep_height: str | None = None

    def check(self, ctx, group):
        _positive_scale(self)

    def handles(self, ctx, group):
        """As for every edit, plus (in 'sections' mode) HEIGHT_SECTIONS cross-sections of each plane,
        cylinder and sphere, evenly spaced along the axis: the vertices of the faces that each section
        cuts (the paper puts a height edit's handles on sections along the axis)."""
        ends = super().handles(ctx, group)
        if ctx.handles == "dense":
            return ends
        h = (ctx.rest - ctx.frame.origin) @ ctx.frame.axis
        rings = [ends]
        for r in (r for r in group if r.kind != "other"):
            faces = ctx.mesh.faces[r.faces]
            low, high = h[faces].min(dim=1).values, h[faces].max(dim=1).values  # each face's height span
            for c in torch.linspace(float(low.min()), float(high.max()), HEIGHT_SECTIONS + 2, dtype=h.dtype)[1:-1]:
                rings.append(faces[(low < c) & (high >= c)].reshape(-1))
        return torch.unique(torch.cat(rings))

    def apply(self, ctx, region, group, x):
        a, origin, rest = ctx.frame.axis.to(x), ctx.frame.origin.to(x), ctx.rest
        h = (x - origin) @ a
        if not self.keep_height:
            return x + (self.scale - 1) * h[:, None] * a
        kept = ctx.group(self.keep_height, self)
        top = float(((rest[torch.cat([r.vertices for r in kept])] - origin) @ a).max())
        own = (rest[torch.unique(torch.cat([r.vertices for r in group]))] - origin) @ a
        if float(own.max()) > top + 1e-9:  # the region rises above the kept group: it grows upward from its top
            return x + (self.scale - 1) * (h - top).clamp_min(0)[:, None] * a
        # it hangs below it (a flange under its base plate, the part standing on the flange's end):
        # what lies below the kept group's main face stretches, and everything above moves up with it
        below = float(((rest[max(kept, key=lambda r: r.area).vertices] - origin) @ a).min())
        return x + (self.scale - 1) * (h.clamp_max(below) - float(own.min()))[:, None] * a


@register_edit
@dataclass(frozen=True)
class Offset(MapEdit):
    """Move a region along the object's axis by `distance` times the object's height (depth edits)."""

    distance: float

    def check(self, ctx, group):
        if abs(_num(self.distance)) >= 0.5:
            raise EditError(f"{self}: |distance| must be below 0.5 of the object's height")

    def apply(self, ctx, region, group, x):
        return x + self.distance * ctx.frame.height * ctx.frame.axis.to(x)


@register_edit
@dataclass(frozen=True)
class Stretch(MapEdit):
    """Stretch a region along a direction about the centre: its 'long' or 'short' principal direction,
    the object's 'axis', or 'free': whichever principal direction the set's rigid features (preserved
    cylinders across it) leave more free length along, so that a narrower part still has room for its
    holes (a block with a bore narrows along the bore, which keeps its diameter and gets shorter)."""

    scale: float
    direction: str = "long"

    def check(self, ctx, group):
        _positive_scale(self)
        if self.direction not in ("long", "short", "axis", "free"):
            raise EditError(f"{self}: direction must be 'long', 'short', 'axis' or 'free'")

    def apply(self, ctx, region, group, x):
        d = self.linear_direction(ctx, group).to(x)
        return x + (self.scale - 1) * (x @ d)[:, None] * d

    def linear_direction(self, ctx, group):
        """The object's axis, or the group's principal direction snapped to the nearest direction of its
        own faces (a plane's normal or its cross with the axis, a cylinder's axis) within SNAP_DEGREES.
        Unsnapped, an uneven group (a base plate and one side face) tilts the direction by a few
        degrees, and the stretch then shears the part."""
        a = ctx.frame.axis
        if self.direction == "axis":
            return a
        which = _freer(self, ctx, group) if self.direction == "free" else self.direction
        d = _principal(ctx.rest[torch.unique(torch.cat([r.vertices for r in group]))], a, which)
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


@register_edit
@dataclass(frozen=True)
class Bulge(MapEdit):
    """A smooth radial bump on a cylindrical region: amplitude (fraction of the radius of `reference`,
    default the region itself) times a Gaussian of the axial position (centre, width in [0, 1])."""

    amplitude: float
    center: float = 0.5
    width: float = 0.15
    reference: str | None = None

    reshapes: ClassVar[bool] = True

    def check(self, ctx, group):
        if not (0 < self.width <= 1 and 0 <= self.center <= 1):
            raise EditError(f"{self}: center must be in [0, 1] and width in (0, 1]")
        wall = _wall_thickness(group, ctx.groups)
        r_ref = ctx.radius_of(self.reference or self.region)
        if wall is not None and -_num(self.amplitude) * r_ref >= wall:
            raise EditError(f"{self}: an inward bulge of {-_num(self.amplitude) * r_ref:.3g} is larger than the wall ({wall:.3g})")
        if _num(self.amplitude) <= -1:
            raise EditError(f"{self}: amplitude <= -1 collapses the region")

    def apply(self, ctx, region, group, x):
        c, axis, _, _, unit = _about_axis(region, group, ctx.frame, x)
        z = (x - c) @ axis
        t = (z - z.min()) / (z.max() - z.min()).clamp_min(1e-12)
        r_ref = ctx.radius_of(self.reference or self.region)
        bump = self.amplitude * r_ref * torch.exp(-0.5 * ((t - self.center) / self.width) ** 2)
        return x + bump[:, None] * unit


@register_edit
@dataclass(frozen=True)
class Preserve(Edit):
    """Keep a feature as it is: mode 'rigid' (shape kept, may move) or 'fixed' (stays in place).

    on: a group the rigid feature stands on without sharing a vertex with it (a gear's teeth on its
    body): each piece of the feature moves by the mean move the edits give that group's vertices next
    to it, and the group lets go of a margin beside it to blend in.
    """

    mode: str = "rigid"
    on: str | None = None

    def check(self, ctx, group):
        if self.mode not in ("rigid", "fixed"):
            raise EditError(f"{self}: mode must be 'rigid' or 'fixed'")
        if self.on is not None:
            if self.mode != "rigid":
                raise EditError(f"{self}: only a rigid feature rides on another group ('on')")
            ctx.group(self.on, self)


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
    reshaped: tuple[str, ...] = ()  # groups an edit takes out of their kind (not held to it, nor judged by it)
    kept_widths: tuple[tuple[str, str], ...] = ()  # (outer, inner) groups whose distance an edit keeps
    # the vertices the edits map (preserved ones aside) and their closed-form targets: the shape the
    # edits ask for, which 'sections' handles leave the solver to reach (`quality.edit_error`)
    edited: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    intended: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3))


def compile_edits(mesh: Mesh, regions: list[Region], groups: dict[str, list[Region]], frame: ObjectFrame,
                  edit_set: EditSet, *, handles: str = "dense") -> Compiled:
    """Handles, targets and slippable regions for one edit set; raises EditError before any solve.

    handles: 'dense', every vertex of an edited region is pinned to its closed-form target; or
    'sections', the paper's handles: only the cross-sections where an edited plane, cylinder or
    sphere ends (`MapEdit.handles`), the solver deforming the rest of it, with local frames that
    stretch along the surfaces (`Constraints.stretch`)."""
    if handles not in HANDLE_MODES:
        raise EditError(f"handles must be one of {', '.join(HANDLE_MODES)}, not {handles!r}")
    p = mesh.vertices
    n = len(p)
    ctx = EditContext(mesh, groups, frame, handles=handles)
    addressed = []  # each edit with the regions it addresses
    for edit in edit_set.edits:
        if not isinstance(edit, (MapEdit, Preserve)):
            raise EditError(f"{edit!r} is no edit: use a MapEdit type (Radial, Height, ...) or Preserve")
        group = ctx.group(edit.region, edit)
        edit.check(ctx, group)
        addressed.append((edit, group))
    preserves = [(e, g) for e, g in addressed if isinstance(e, Preserve)]
    maps = [(e, g) for e, g in addressed if isinstance(e, MapEdit)]
    fixed = torch.zeros(n, dtype=torch.bool)
    rigid: dict[str, torch.Tensor] = {}
    ground: dict[str, torch.Tensor] = {}  # a rigid feature -> the mask of the group it stands on
    for edit, group in preserves:
        ids = torch.unique(torch.cat([r.vertices for r in group]))
        if edit.mode == "fixed":
            fixed[ids] = True
        else:
            rigid[edit.region] = ids
        if edit.on is not None:
            ground[edit.region] = _mask(n, torch.cat([r.vertices for r in ctx.group(edit.on, edit)]))
    ctx.rigid = [r for e, g in preserves if e.mode == "rigid" for r in g]
    targets = p.clone()
    owned = torch.zeros(n, dtype=torch.bool)
    done: dict[type, torch.Tensor] = {}
    moves: dict[str, tuple[int, float]] = {}
    edited = torch.zeros(n, dtype=torch.bool)
    for edit, group in maps:
        ids = torch.unique(torch.cat([r.vertices for r in group]))
        edited[ids] = True
        # each vertex once per type of edit: where two radial edits meet (a plate's rim and side) the first
        # wins; edits of different types compose (radial, then height)
        mapped = done.setdefault(type(edit), torch.zeros(n, dtype=torch.bool))
        for region, vid in edit.parts(ctx, group, ids[~mapped[ids]]):
            vid = vid[~mapped[vid]]
            targets[vid] = edit.apply(ctx, region, group, targets[vid])
            mapped[vid] = True
        moves[f"{type(edit).__name__.lower()} on {edit.region!r}"] = (len(ids), float((targets[ids] - p[ids]).detach().norm(dim=1).max()))
        owned[edit.handles(ctx, group)] = True
    linear = [(e, g) for e, g in maps if e.linear_direction(ctx, g) is not None]
    preserved = dict(rigid)
    reference = p.clone()
    for name in list(rigid):
        follow = _follow_linear(groups[name], linear, ctx)
        if follow is not None:
            targets[follow] = reference[follow] = _linear_map(linear, ctx, p[follow])
            owned[follow] = True
            rigid[name] = rigid[name][~torch.isin(rigid[name], follow)]
            if len(rigid[name]) == 0:
                del rigid[name]
    # A preserved feature that an edit touches moves with it, unchanged: each connected piece (each
    # hole of a set of holes) translates by the mean displacement the edits give the vertices it
    # shares with them (a hole in a widened plate, a mug's handle), or by that of the vertices next to
    # it of the group it stands on (`Preserve.on`: a gear's tooth on its widened body); untouched
    # pieces stay rigid.
    # A linear edit (a stretch) moves a piece by its value at the piece's centre rather than at the
    # shared vertices: a boss standing on one end of its footprint would otherwise lag behind the part
    # around it, and the faces between them fold.
    # Where the piece then disagrees with the edit at the shared vertices, the edit lets go of a
    # margin wide enough (`_blend_rings`) that the free vertices in it are strained by BLEND_STRAIN at most.
    carried = torch.zeros(n, dtype=torch.bool)
    margins: list[tuple[torch.Tensor, int]] = []
    rigid_pieces = [(name, piece) for name, ids in rigid.items() for piece in mesh.pieces(ids)]
    for name, piece in rigid_pieces:
        shared = piece[owned[piece]]
        if name in ground:
            shared = torch.nonzero(mesh.grown(_mask(n, piece), 1) & ground[name] & owned).squeeze(1)
        if len(shared):
            move = (targets[shared] - p[shared]).mean(dim=0)
            if linear:
                ends = torch.stack([p[shared].mean(dim=0), p[piece].mean(dim=0)])
                along = _linear_map(linear, ctx, ends) - ends
                lag = along[1] - along[0]
                move = move + lag
                margins.append((piece, _blend_rings(mesh, float(lag.norm()))))
            targets[piece] = p[piece] + move
            carried[piece] = True
    # where an edit moves part of a fixed region (a hole that grows in a plate that stays), the edit
    # wins, and the fixed region lets go of a margin around it, which slides in its own surface
    moved = fixed & owned
    if bool(moved.any()):
        fixed &= ~mesh.grown(moved, MARGIN_RINGS)
    keep = torch.zeros(n, dtype=torch.bool)
    for ids in rigid.values():
        keep[ids] = True
    keep |= fixed
    if bool((keep & owned).any()):
        owned &= ~mesh.grown(keep, MARGIN_RINGS)  # preserved features win, with a margin to blend in
    # and what a feature stands on; with 'sections' handles only the ring next to the feature: further
    # out lie the group's own section handles (the bottom of each gap between a gear's teeth), and
    # letting them go leaves the gap bottoms to lag behind the widened body
    for name in ground.keys() & rigid.keys():
        owned &= ~mesh.grown(_mask(n, rigid[name]), MARGIN_RINGS if handles == "dense" else 1)
    for piece, rings in margins:
        if rings > MARGIN_RINGS:
            owned &= ~mesh.grown(_mask(n, piece), rings)
    handles_mask = owned | fixed | carried
    targets[fixed] = p[fixed]
    both = [k for k, ids in rigid.items() if bool(fixed[ids].any())]
    if both:
        raise EditError(f"{edit_set.name}: region(s) {', '.join(both)} are preserved both rigid and fixed; choose one")
    pinned = torch.nonzero(handles_mask).squeeze(1)
    if len(pinned) == 0:
        raise EditError(f"{edit_set.name}: the edits leave no handle vertex; add an edit or a fixed region")
    reshaped = tuple(part for e, _ in maps if e.reshapes for part in e.region.split("+"))
    left_out = {id(r) for e, g in maps if e.reshapes for r in g}
    by_edits = edited & ~keep & ~carried  # what the edits map, preserved features aside
    slip = []
    for r in regions:
        if r.kind == "other" or id(r) in left_out or bool(handles_mask[r.vertices].all()):
            continue
        if any(bool(torch.isin(r.vertices, ids).all()) for ids in rigid.values()):
            continue  # wholly inside a preserved feature: the rigid term keeps it (a tooth's flank reaching
            # down into the margin its body lets go of stays a cylinder there)
        direction = r.fit.axis if isinstance(r.fit, CylinderFit) else r.fit.normal if isinstance(r.fit, PlaneFit) else None
        # the plane the object stands on stays put, unless an edit maps it off itself (a deeper well)
        ids = r.vertices[by_edits[r.vertices]]
        support = _supports(r, frame) and not (len(ids) and float(((targets[ids] - p[ids]).detach() @ r.fit.normal).abs().max()) > SUPPORT_LIFT)
        slip.append(SlipRegion("support" if support else r.kind, r.vertices, direction))
    slip += [SlipRegion("rigid", piece) for _, piece in rigid_pieces if not bool(carried[piece].all())]
    widths = tuple(w for e, _ in maps if (w := e.kept_width()) is not None)
    edited = torch.nonzero(by_edits).squeeze(1)
    return Compiled(edit_set, Constraints(pinned, slip, stretch=handles == "sections", fit_to_handles=handles == "sections"), targets[pinned], preserved, reference, moves, reshaped, widths,
                    edited, targets[edited])


def _follow_linear(group: list[Region], linear, ctx: EditContext) -> torch.Tensor | None:
    """Vertices of the preserved cylinders in `group` that lie along a linear edit's direction (a bore
    through a block that gets longer): such an edit keeps their diameter, so they follow it and
    lengthen with the part; held rigid they would stick out of it or sink into it."""
    directions = [edit.linear_direction(ctx, g) for edit, g in linear]
    along = [r.vertices for r in group if isinstance(r.fit, CylinderFit)
             and any(abs(float(r.fit.axis @ d)) > 0.99 for d in directions)]
    return torch.unique(torch.cat(along)) if along else None


def _linear_map(linear, ctx: EditContext, x: torch.Tensor) -> torch.Tensor:
    """x mapped by every linear edit of a set, in order."""
    for edit, group in linear:
        x = edit.apply(ctx, None, group, x)
    return x


def _supports(region: Region, frame: ObjectFrame) -> bool:
    """A plane the object stands on: facing down the axis at its support end. The solver keeps it in
    place (its points slide in it), so no variant lifts off or tilts on the table."""
    if not isinstance(region.fit, PlaneFit) or float(region.fit.normal @ frame.axis) > -0.99:
        return False
    return abs(float((region.fit.point - frame.origin) @ frame.axis)) < 1e-3


def _parts(group: list[Region], ids: torch.Tensor | None, mesh: Mesh | None = None):
    """How an edit walks a group: cylinder by cylinder when the group is only cylinders (holes, a
    wall, a bore, each about its own axis); connected piece by piece when a mesh is given; else all
    at once."""
    if all(isinstance(r.fit, CylinderFit) for r in group):
        return [(r, r.vertices) for r in sorted(group, key=lambda r: -r.area)]
    if mesh is not None:
        return [(None, piece) for piece in mesh.pieces(ids)]
    return [(None, ids)]


def _cylinder_of(region: Region | None, group: list[Region], frame: ObjectFrame):
    """(centre, axis, radius) a radial edit uses: the cylinder itself, the group's dominant cylinder
    (over half its area), or the object's axis."""
    if region is not None and isinstance(region.fit, CylinderFit):
        return region.fit.center, region.fit.axis, region.fit.radius
    big = dominant_cylinder(group)
    if big is not None:
        return big.fit.center, big.fit.axis, big.fit.radius
    return frame.origin, frame.axis, None


def _about_axis(region: Region | None, group: list[Region], frame: ObjectFrame, x: torch.Tensor):
    """x split about the edit's cylinder axis: (centre, axis, the part along the axis, the radial part,
    its unit direction)."""
    c, axis, _ = _cylinder_of(region, group, frame)
    c, axis = c.to(x), axis.to(x)
    d = x - c
    along = (d @ axis)[:, None] * axis
    radial = d - along
    return c, axis, along, radial, radial / radial.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _num(x) -> float:
    """A parameter's value, also when it is a tensor that carries gradients."""
    return float(x.detach()) if isinstance(x, torch.Tensor) else float(x)


def _wall_thickness(group, groups) -> float | None:
    """Radial distance from the group's cylinder to the nearest coaxial inward cylinder, if any."""
    outer = [r for r in group if isinstance(r.fit, CylinderFit) and not r.inward]
    inner = [r for rs in groups.values() for r in rs if isinstance(r.fit, CylinderFit) and r.inward]
    gaps = [o.fit.radius - i.fit.radius for o in outer for i in inner
            if abs(float(o.fit.axis @ i.fit.axis)) > 0.99 and i.fit.radius < o.fit.radius]
    return min(gaps) if gaps else None


def _freer(edit: Stretch, ctx: EditContext, group: list[Region]) -> str:
    """'long' or 'short': the one along which more of the group's length is free of the set's rigid
    cylinders lying across it (those along it follow the stretch)."""
    rest = ctx.rest

    def free(which):
        d = replace(edit, direction=which).linear_direction(ctx, group)
        t = rest[torch.unique(torch.cat([r.vertices for r in group]))] @ d
        spans = sorted((float((rest[r.vertices] @ d).min()), float((rest[r.vertices] @ d).max())) for r in ctx.rigid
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


def _mask(n: int, ids: torch.Tensor) -> torch.Tensor:
    mask = torch.zeros(n, dtype=torch.bool)
    mask[ids] = True
    return mask


def _blend_rings(mesh: Mesh, gap: float) -> int:
    """Rings of free vertices over which a preserved piece `gap` away from where an edit would put
    its surroundings blends in with strain BLEND_STRAIN at most (MARGIN_RINGS at least)."""
    e = mesh.vertices[mesh.faces[:, [0, 1, 2]]] - mesh.vertices[mesh.faces[:, [1, 2, 0]]]
    return max(MARGIN_RINGS, int(np.ceil(gap / (BLEND_STRAIN * float(e.norm(dim=-1).mean())))))
