"""Which region is which: role names (wall, bore, teeth, holes, ...) for detected regions, and the
object's frame; what edits and presets address.

Output contract of `name_regions`: role name -> a non-empty list of regions, using only the names of
`ROLES[category]`, so a preset written for the built-ins (whose generators label their parts) applies
to any mesh of the category. A category's rule reads the regions' kinds, fits and sizes only; where it
finds nothing it recognises it returns {} and the presets say which role they miss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .fit import tangent_basis
from .mesh import Mesh, face_area_vectors
from .regions import Region

TEETH_FROM = 0.15  # on a gear without labels, teeth start this share of the tooth height above the root circle
MIN_TEETH = 6  # a gear without labels has at least this many teeth (separate pieces above the root circle)
MIN_TOOTH_HEIGHT = 0.03  # of the tip radius (gears of 100 teeth have 4.4 %; a 32-gon's facets 0.5 %)
MIN_FLATS = 4  # a nut without labels has at least this many flats about its bore
THROUGH_PROBE = 0.02  # a through hole: the axis this far (unit box) beyond each end is outside the solid
HOLE_RADIUS = 0.2  # a blind hole in a bracket is narrower than this share of the object's size (a cup's inside is not)


@dataclass
class ObjectFrame:
    """The object's main axis (unit, pointing away from its support), support point and axial size."""

    axis: torch.Tensor
    origin: torch.Tensor
    height: float
    extent_radius: dict = field(default_factory=dict)  # group name -> largest distance from the axis


def name_regions(mesh: Mesh, regions: list[Region], category: str | None) -> dict[str, list[Region]]:
    """Named region groups: from semantic labels where the mesh has them, else by the category's rule
    (names of ROLES[category] only, each with at least one region; {} for an unknown category)."""
    if mesh.labels:
        groups: dict[str, list[Region]] = {}
        for r in regions:
            for part in _label_parts(mesh, r):
                groups.setdefault(part.name, []).append(part)
        return groups
    rule = _ROLE_RULES.get(category or "")
    return {} if rule is None else {k: v for k, v in rule(mesh, regions).items() if v}


def _label_parts(mesh: Mesh, region: Region) -> list[Region]:
    """A region as its label names it, or, where it runs into other labels (some of its faces lie
    wholly in another), cut at them: one part per label, that label's vertices of the region and the
    faces among them, of the region's kind and fit. A gear's face planes run out into its teeth and its
    flanks down to the root land; cut, the body ends where the teeth begin, and each tooth is a piece
    of its own (no vertex of the root land joins two), as the generator labels them."""
    faces = mesh.faces[region.faces]
    apart = ~torch.isin(faces, mesh.labels[region.name]).any(dim=1) if region.name else torch.ones(len(faces), dtype=torch.bool)
    foreign = [name for name, ids in mesh.labels.items()
               if name != region.name and bool((torch.isin(faces, ids).all(dim=1) & apart).any())]
    if not foreign:
        return [region] if region.name else []
    parts = []
    for name in ([region.name] if region.name else []) + foreign:
        ids = mesh.labels[name]
        inside = torch.isin(faces, ids).all(dim=1)
        if bool(inside.any()):
            part_faces = region.faces[inside]
            area = float(face_area_vectors(mesh.faces[part_faces], mesh.vertices).norm(dim=1).sum() / 2)
            parts.append(replace(region, faces=part_faces, vertices=region.vertices[torch.isin(region.vertices, ids)],
                                 area=area, name=name, whole=region))
    return parts


def object_frame(mesh: Mesh, groups: dict[str, list[Region]], regions: list[Region]) -> ObjectFrame:
    """Axis of the main cylinder (wall, shank, bore, ...), pointing away from the support plane."""
    cylinders = [r for r in regions if r.kind == "cylinder"]
    support = next((r for name in ("bottom", "base") for r in groups.get(name, []) if r.kind == "plane"), None)
    primary = next((max(cyl, key=lambda r: r.area) for name in ("wall", "shank", "thread", "bore")
                    if (cyl := [r for r in groups.get(name, []) if r.kind == "cylinder"])), None)
    centre = primary.fit.center if primary is not None else mesh.vertices.mean(dim=0)
    if primary is not None:
        axis = primary.fit.axis.clone()
    elif support is not None:
        axis = -support.fit.normal.clone()
    elif cylinders:
        widest = max(cylinders, key=lambda r: r.area)
        axis, centre = widest.fit.axis.clone(), widest.fit.center
    else:  # through the centroid of the largest face (a gear blank without a bore turns about it)
        face = max((r for r in regions if r.kind == "plane"), key=lambda r: r.area)
        axis, centre = face.fit.normal.clone(), _area_centroid(mesh, face)
    if support is not None and float(support.fit.normal @ axis) > 0:
        axis = -axis
    elif support is None:
        z = mesh.vertices @ axis
        if float(z.max() - z.mean()) < float(z.mean() - z.min()):  # heavier end down
            axis = -axis
    z = mesh.vertices @ axis
    origin = centre + axis * (z.min() - centre @ axis)  # on the axis, at the support end
    radial = {}
    for name, group in groups.items():
        d = mesh.vertices[torch.cat([r.vertices for r in group])] - origin
        radial[name] = float((d - (d @ axis)[:, None] * axis).norm(dim=1).max())
    return ObjectFrame(axis, origin, float(z.max() - z.min()), radial)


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
    return groups


def _gear_roles(mesh, regions):
    """Bore, body and teeth, the way a built-in gear labels them: the teeth are what lies more than
    TEETH_FROM of the tooth height above the root circle, so each tooth is a piece of its own and
    moves as one in a 'teeth kept' edit; the rest is the body. The root circle is the least radius of
    the outer boundary of the gear's largest face. Where that gives no set of teeth (a bevel gear,
    whose root is a cone), root and tip are taken per slice along the axis (`_teeth_by_slices`).
    A gear without a bore (a blank) turns about its largest face's normal through that face's
    centroid, and is a gear only where teeth are found."""
    cyl, planes = _axis_rules(mesh, regions)
    bore = next((r for r in cyl if r.inward), None)
    if bore is None and not planes:
        return {}
    axis = bore.fit.axis if bore is not None else planes[0].fit.normal
    faces = _perpendicular_planes(planes, axis)[:2]
    if not faces:
        return {}
    centre = bore.fit.center if bore is not None else _area_centroid(mesh, faces[0])
    d = mesh.vertices - centre
    z = d @ axis
    radial = d - z[:, None] * axis
    r = radial.norm(dim=1)
    outline = _outer_boundary(mesh, faces[0], r)
    root, tip = float(r[outline].min()), float(r.max())
    by_circle = (r > root + TEETH_FROM * (tip - root), root) if tip - root >= MIN_TOOTH_HEIGHT * tip else None
    for candidate in (by_circle, _teeth_by_slices(axis, z, radial, r)):
        if candidate is not None and _are_teeth(mesh, *candidate, r):
            teeth = candidate[0]
            break
    else:
        if bore is None:
            return {}
        teeth = torch.zeros_like(r, dtype=torch.bool)
    body = ~teeth
    groups = {}
    if bore is not None:
        body[bore.vertices] = False
        groups["bore"] = [bore]
    groups["body"] = [_vertex_region(mesh, body)]
    if teeth.any():
        groups["teeth"] = [_vertex_region(mesh, teeth)]
    return groups


def _area_centroid(mesh: Mesh, region: Region) -> torch.Tensor:
    """The centroid of a region's surface (its triangles weighted by area): a gear face's centre."""
    corners = mesh.vertices[mesh.faces[region.faces]]
    area = face_area_vectors(mesh.faces[region.faces], mesh.vertices).norm(dim=1)
    return (corners.mean(dim=1) * area[:, None]).sum(dim=0) / area.sum()


def _are_teeth(mesh: Mesh, teeth: torch.Tensor, root: float, r: torch.Tensor) -> bool:
    """At least MIN_TEETH pieces, nearly every one reaching the tip circle (a cup's outside with its
    handle is no set of teeth: only the handle reaches that far)."""
    tip = float(r.max())
    tips = [bool((r[piece] > tip - 0.1 * (tip - root)).any()) for piece in mesh.pieces(torch.nonzero(teeth).squeeze(1))]
    return sum(tips) >= MIN_TEETH and sum(tips) >= 0.8 * len(tips)


def _teeth_by_slices(axis: torch.Tensor, z: torch.Tensor, radial: torch.Tensor, r: torch.Tensor,
                     slices: int = 16, phases: int = 8) -> tuple[torch.Tensor, float] | None:
    """Teeth of a gear whose root radius changes along the axis (a bevel gear). The tooth count N is
    the strongest angular frequency of the outermost vertices; then, per slice along the axis, root
    and tip are the least and largest outer radius over the tooth's phase (all N teeth pooled into
    `phases` bins, so that no bin is empty), and the teeth are what lies TEETH_FROM of the slice's
    tooth height above its root. Returns the teeth and the least root, or None where no slice has
    teeth as high as MIN_TOOTH_HEIGHT."""
    basis = tangent_basis(axis)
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

    boundary = mesh.boundary_edges(region.faces).numpy()
    n = mesh.num_vertices
    _, label = connected_components(sp.coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n)),
                                    directed=False)
    ids = np.unique(boundary)
    far = ids[int(np.argmax(r[ids].numpy()))]
    return torch.from_numpy(ids[label[ids] == label[far]])


def _vertex_region(mesh: Mesh, inside: torch.Tensor) -> Region:
    """An `other` region made of the vertices in the mask `inside` (and the faces among them)."""
    faces = torch.nonzero(inside[mesh.faces].all(dim=1)).squeeze(1)
    area = float(face_area_vectors(mesh.faces[faces], mesh.vertices).norm(dim=1).sum() / 2)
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
        return groups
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
    return groups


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
    return groups


_ROLE_RULES = {"container": _container_roles, "gear": _gear_roles, "fastener": _fastener_roles, "bracket": _bracket_roles}
# the names each category's rule may give (`name_regions`' contract)
ROLES = {"container": ("wall", "inner_wall", "bottom", "rim", "inner_bottom"), "gear": ("bore", "body", "teeth"),
         "fastener": ("bore", "flats", "outer", "shank", "thread", "head"), "bracket": ("holes", "bosses", "base", "flange")}

