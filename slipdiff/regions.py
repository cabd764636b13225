"""Slippable regions: split a prepared mesh into planar, cylindrical and spherical patches (and the rest).

Method: greedy primitive fitting with region growing over the face graph. A face is a seed; from it
a plane, a cylinder and a sphere are each grown across smooth edges (dihedral angle below
`sharp_deg`), admitting a neighbour face while its three vertices lie within `tol` of the primitive
and its normal agrees with the primitive's normal there, refitting as the patch grows. The primitive
that covers the largest area wins (a cylinder must beat the plane clearly, since a narrow strip of a
cylinder is also nearly flat); its faces leave the pool, and the next seed (the largest face left)
starts. Faces no primitive explains are grouped into connected `other` regions, and so are the faces
of labels the mesh declares free-form (a thread: small patches of a helicoid pass for cylinders and
spheres, and a radial edit of the thread would then seem to break them).

These are exactly the surfaces whose rigid slippable motions the deformation must keep (Gelfand &
Guibas 2004): a plane slips in 3 directions, a cylinder in 2, a sphere in 3.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch
from . import fit as fit_module
from .cache import cached, code_digest
from .errors import FitError
from .fit import CylinderFit, PlaneFit, SphereFit, fit_cylinder, fit_plane, fit_sphere
from .mesh import Mesh

KINDS = ("plane", "cylinder", "sphere", "other")
MAX_RELATIVE_RMS = 0.01  # a cylinder or sphere region fits within 1 % of its radius (RMS)


@dataclass
class Region:
    """One slippable (or not) patch of the surface, in the unit frame.

    faces / vertices: ids into the mesh. fit: the primitive (None for `other`). rms: RMS distance of
    the region's vertices to the primitive. inward: the surface faces the axis or centre (a bore,
    a hole, the inside of a cup). name: the semantic label covering most of it, when the mesh has labels.
    """

    kind: str
    faces: torch.Tensor
    vertices: torch.Tensor
    fit: PlaneFit | CylinderFit | SphereFit | None
    rms: float
    area: float
    inward: bool = False
    name: str | None = None
    whole: "Region | None" = None  # the detected region this one was cut from at a label (`roles._label_parts`)


@dataclass
class _Surface:
    """Per-face data the growth reads, computed once per mesh."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    centroids: np.ndarray
    areas: np.ndarray
    graph: sp.csr_matrix  # face adjacency across smooth edges

    def neighbours(self, faces: np.ndarray) -> np.ndarray:
        """Faces adjacent to `faces` across smooth edges (with repeats)."""
        ptr = self.graph.indptr
        lens = ptr[faces + 1] - ptr[faces]
        offsets = np.repeat(ptr[faces] - np.cumsum(lens) + lens, lens) + np.arange(lens.sum())
        return self.graph.indices[offsets]


def detect_regions(
    mesh: Mesh,
    *,
    tol: float = 0.004,
    normal_deg: float = 15.0,
    sharp_deg: float = 40.0,
    min_area: float = 0.002,
) -> list[Region]:
    """Segment `mesh` into slippable regions, largest first, then `other` regions.

    tol: largest vertex distance to a primitive (unit frame). normal_deg: largest angle between a face
    normal and the primitive's normal at the face. sharp_deg: edges sharper than this stop growth.
    min_area: primitive regions smaller than this share of the surface area count as `other`.
    """
    surf = _surface(mesh, sharp_deg)
    total = surf.areas.sum()
    freeform = _freeform_faces(mesh)
    free = ~freeform
    cos_tol = np.cos(np.radians(normal_deg))
    found: list[Region] = []
    order = np.argsort(-surf.areas, kind="stable")
    rejected = np.zeros(len(surf.faces), dtype=bool)
    for seed in order:
        if not free[seed] or rejected[seed]:
            continue
        best = _best_primitive(surf, seed, free, tol, cos_tol)
        if best is None or surf.areas[best[1]].sum() < min_area * total:
            ring = _ring(surf, np.array([seed]), free, rings=1)
            rejected[ring] = True
            continue
        kind, faces, fit = best
        free[faces] = False
        found.append(_region(mesh, surf, kind, faces, _fit(surf, faces, kind, newton_iters=100) or fit))
    found.sort(key=lambda r: -r.area)
    found += _leftovers(mesh, surf, free | freeform)
    return found


def cached_regions(mesh: Mesh, **options) -> list[Region]:
    """`detect_regions(mesh, **options)`, kept on disk (`cache.cached`) by the mesh (vertices, faces,
    labels), the options and the detection's code (this module and `fit`), so that a run, a worker
    process or a DataLoader transform pays for it once per object (0.1-4.6 s for a built-in on this
    machine) and a changed detection never reads what the old one found."""
    key = [mesh.vertices.cpu().numpy().round(9).tobytes(), mesh.faces.cpu().numpy().tobytes(),
           repr((sorted(mesh.freeform), sorted(options.items()))).encode(), code_digest(sys.modules[__name__], fit_module)]
    key += [name.encode() + mesh.labels[name].cpu().numpy().tobytes() for name in sorted(mesh.labels)]
    return cached("regions", mesh.name, b"".join(key), lambda: detect_regions(mesh, **options))


def _freeform_faces(mesh: Mesh) -> np.ndarray:
    """Faces whose three vertices all carry a label the mesh declares free-form."""
    inside = np.zeros(mesh.num_vertices, dtype=bool)
    for name in mesh.freeform:
        inside[mesh.labels[name].numpy()] = True
    return inside[mesh.faces.numpy()].all(axis=1)


def _surface(mesh: Mesh, sharp_deg: float) -> _Surface:
    tm = mesh.to_trimesh()
    adj = tm.face_adjacency
    smooth = tm.face_adjacency_angles < np.radians(sharp_deg)
    a = adj[smooth]
    n = len(tm.faces)
    graph = sp.coo_matrix((np.ones(2 * len(a)), (np.r_[a[:, 0], a[:, 1]], np.r_[a[:, 1], a[:, 0]])), shape=(n, n)).tocsr()
    return _Surface(
        np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.face_normals), np.asarray(tm.triangles_center),
        np.asarray(tm.area_faces), graph,
    )


def _ring(surf: _Surface, faces: np.ndarray, free: np.ndarray, rings: int) -> np.ndarray:
    """`faces` and their free smooth neighbours up to `rings` steps away."""
    inside = np.zeros(len(surf.faces), dtype=bool)
    inside[faces] = True
    frontier = faces
    for _ in range(rings):
        nb = np.unique(surf.neighbours(frontier))
        nb = nb[free[nb] & ~inside[nb]]
        if len(nb) == 0:
            break
        inside[nb] = True
        frontier = nb
    return np.flatnonzero(inside)


def _best_primitive(surf, seed, free, tol, cos_tol):
    candidates = []
    plane = _grow(surf, np.array([seed]), free, "plane", tol, cos_tol)
    if plane is not None:
        candidates.append(("plane", *plane))
    start = _ring(surf, np.array([seed]), free, rings=3)
    for kind in ("cylinder", "sphere"):
        grown = _grow(surf, start, free, kind, tol, cos_tol) if len(start) >= 4 else None
        if grown is not None:
            candidates.append((kind, *grown))
    if not candidates:
        return None
    areas = {k: surf.areas[f].sum() for k, f, _ in candidates}
    # A curved primitive must explain clearly more than the flat one to be preferred over it.
    def score(c):
        return areas[c[0]] / (1.0 if c[0] == "plane" else 1.5)

    return max(candidates, key=score)


def _fit(surf, faces, kind, newton_iters=0):
    """Fit a primitive to the faces' vertices; growth uses the closed-form start (newton_iters=0)."""
    verts = np.unique(surf.faces[faces])
    pts = torch.from_numpy(surf.vertices[verts])
    try:
        if kind == "plane":
            return fit_plane(pts)
        if kind == "cylinder":
            normals = torch.from_numpy(surf.normals[faces] * surf.areas[faces, None])
            fit = fit_cylinder(pts, normals, max_iter=newton_iters)
        else:
            fit = fit_sphere(pts, max_iter=newton_iters)
        return fit if fit.radius < 2.0 else None
    except FitError:
        return None


def _distance_and_normal(fit, pts):
    """Unsigned distance of points to the primitive and its unit normal there (numpy, (N,), (N, 3))."""
    if isinstance(fit, PlaneFit):
        n = fit.normal.numpy()
        return np.abs((pts - fit.point.numpy()) @ n), np.broadcast_to(n, pts.shape)
    if isinstance(fit, CylinderFit):
        a = fit.axis.numpy()
        d = pts - fit.center.numpy()
        radial = d - (d @ a)[:, None] * a
        rho = np.linalg.norm(radial, axis=1)
        return np.abs(rho - fit.radius), radial / np.maximum(rho, 1e-12)[:, None]
    d = pts - fit.center.numpy()
    rho = np.linalg.norm(d, axis=1)
    return np.abs(rho - fit.radius), d / np.maximum(rho, 1e-12)[:, None]


def _admissible(surf, faces, fit, tol, cos_tol):
    dist, _ = _distance_and_normal(fit, surf.vertices[surf.faces[faces]].reshape(-1, 3))
    _, normal = _distance_and_normal(fit, surf.centroids[faces])
    close = dist.reshape(-1, 3).max(axis=1) < tol
    aligned = np.abs((surf.normals[faces] * normal).sum(axis=1)) > cos_tol
    return close & aligned


def _grow(surf, start, free, kind, tol, cos_tol):
    """Grow a primitive from the faces `start`; returns (faces, fit) or None."""
    fit = _fit(surf, start, kind)
    if fit is None:
        return None
    region = start[_admissible(surf, start, fit, tol, cos_tol)]
    if len(region) == 0:
        return None
    inside = np.zeros(len(surf.faces), dtype=bool)
    inside[region] = True
    frontier, fitted_area = region, surf.areas[region].sum()
    while len(frontier):
        nb = np.unique(surf.neighbours(frontier))
        nb = nb[free[nb] & ~inside[nb]]
        frontier = nb[_admissible(surf, nb, fit, tol, cos_tol)] if len(nb) else nb
        inside[frontier] = True
        area = surf.areas[inside].sum()
        if area > 1.5 * fitted_area:
            refit = _fit(surf, np.flatnonzero(inside), kind)
            if refit is None:
                return None
            fit, fitted_area = refit, area
    region = np.flatnonzero(inside)
    fit = _fit(surf, region, kind)
    if fit is None:
        return None
    keep = _admissible(surf, region, fit, tol, cos_tol)
    if not keep.any():
        return None
    if kind != "plane":  # a bent tube or a torus is not a cylinder: demand a close fit relative to the radius
        dist, _ = _distance_and_normal(fit, surf.vertices[np.unique(surf.faces[region[keep]])])
        if np.sqrt((dist**2).mean()) > MAX_RELATIVE_RMS * fit.radius:
            return None
    return region[keep], fit


def _region(mesh: Mesh, surf: _Surface, kind: str, faces: np.ndarray, fit) -> Region:
    verts = np.unique(surf.faces[faces])
    dist, normal = _distance_and_normal(fit, surf.vertices[verts])
    inward = False
    if kind == "plane" and float((surf.normals[faces] * surf.areas[faces, None]).sum(axis=0) @ fit.normal.numpy()) < 0:
        fit = replace(fit, normal=-fit.normal)  # plane normals point out of the solid
    if kind != "plane":
        _, n_at = _distance_and_normal(fit, surf.centroids[faces])
        inward = bool(((surf.normals[faces] * n_at).sum(axis=1) * surf.areas[faces]).sum() < 0)
    return Region(
        kind=kind,
        faces=torch.from_numpy(faces.astype(np.int64)),
        vertices=torch.from_numpy(verts.astype(np.int64)),
        fit=fit,
        rms=float(np.sqrt((dist**2).mean())),
        area=float(surf.areas[faces].sum()),
        inward=inward,
        name=_label(mesh, verts),
    )


def _leftovers(mesh: Mesh, surf: _Surface, free: np.ndarray) -> list[Region]:
    """Connected groups of unexplained faces, as `other` regions."""
    ids = np.flatnonzero(free)
    if len(ids) == 0:
        return []
    sub = surf.graph[ids][:, ids]
    _, comp = sp.csgraph.connected_components(sub, directed=False)
    out = []
    for c in np.unique(comp):
        faces = ids[comp == c]
        verts = np.unique(surf.faces[faces])
        out.append(
            Region("other", torch.from_numpy(faces), torch.from_numpy(verts), None, 0.0,
                   float(surf.areas[faces].sum()), name=_label(mesh, verts))
        )
    out.sort(key=lambda r: -r.area)
    return out


def dominant_cylinder(group: list[Region]) -> Region | None:
    """The group's largest cylinder where it covers over half the group's area (a wall, a bore), else
    None: a strip of tooth flank in a gear's body is no cylinder of the body."""
    cylinders = [r for r in group if isinstance(r.fit, CylinderFit)]
    big = max(cylinders, key=lambda r: r.area, default=None)
    return big if big is not None and big.area > 0.5 * sum(r.area for r in group) else None


def _label(mesh: Mesh, verts: np.ndarray) -> str | None:
    """The semantic label that covers most (over half) of these vertices, if any."""
    best, share = None, 0.5
    for name, ids in mesh.labels.items():
        s = np.isin(verts, ids.numpy()).mean()
        if s > share:
            best, share = name, s
    return best


def region_summary(mesh: Mesh, region: Region) -> dict:
    """A region as plain JSON data, lengths and positions in the input's own units."""
    s = mesh.scale
    out = {"kind": region.kind, "vertex_count": int(len(region.vertices)), "face_count": int(len(region.faces)),
           "rms": region.rms * s, "area": region.area * s * s}
    if region.name:
        out["name"] = region.name
    fit = region.fit
    if isinstance(fit, CylinderFit):
        out.update(center=mesh.to_input_units(fit.center).tolist(), axis=fit.axis.tolist(), radius=fit.radius * s,
                   height=fit.height * s, newton_iterations=fit.iterations, converged=fit.converged,
                   inward=region.inward)
    elif isinstance(fit, SphereFit):
        out.update(center=mesh.to_input_units(fit.center).tolist(), radius=fit.radius * s,
                   newton_iterations=fit.iterations, converged=fit.converged, inward=region.inward)
    elif isinstance(fit, PlaneFit):
        out.update(point=mesh.to_input_units(fit.point).tolist(), normal=fit.normal.tolist())
    return out


def face_kinds(mesh: Mesh, regions: list[Region]) -> np.ndarray:
    """Per-face region kind index into KINDS (for pictures)."""
    kinds = np.full(mesh.num_faces, KINDS.index("other"))
    for r in regions:
        kinds[r.faces.numpy()] = KINDS.index(r.kind)
    return kinds



def mesh_summary(mesh: Mesh, regions: list[Region]) -> dict:
    """What `slipdiff inspect --json` prints: the prepared mesh and its regions, in input units."""
    return {"name": mesh.name, "category": mesh.category, "vertices": mesh.num_vertices, "faces": mesh.num_faces,
            "watertight": mesh.watertight, "repairs": list(mesh.repairs), "scale": mesh.scale,
            "offset": mesh.offset.tolist(), "units": mesh.units,
            "labels": {k: int(len(v)) for k, v in mesh.labels.items()},
            "regions": [region_summary(mesh, r) for r in regions]}
