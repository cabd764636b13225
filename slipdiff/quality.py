"""Quality figures of a deformed variant, and the baselines they are compared with.

Figures (unit-frame lengths): handle_error, slippage_residual (refit of every plane, cylinder and
sphere region that was edited, preserved or left free: RMS over radius or extent, less the same
figure on the canonical mesh, the largest),
preserved_error (largest relative change of a preserved attribute: radius of a preserved cylinder
or sphere, shape of a preserved feature after rigid alignment, wall thickness kept by a shift edit),
inverted_faces, self_intersections, watertight, triangle quality ratio.

Baselines on the same edits: uniform scaling and axis-aligned scaling fitted to the handle targets
by least squares, and libigl's ARAP with the same handles and targets.
"""

from __future__ import annotations

import numpy as np
import torch

from .edits import Compiled
from .fit import CylinderFit, SphereFit, fit_cylinder, fit_plane, fit_sphere
from .mesh import Mesh, face_area_vectors
from .regions import Region, dominant_cylinder
from .roles import ObjectFrame


def quality(mesh: Mesh, regions: list[Region], groups: dict, compiled: Compiled, vertices: torch.Tensor,
            inside_before: np.ndarray | None = None) -> dict:
    """All figures for one variant (vertices (N, 3), unit frame); inside_before: `inside_faces` of the
    canonical mesh, computed once for all its variants (else here)."""
    v = vertices.detach().to(torch.float64).cpu()
    p = mesh.vertices
    h = compiled.constraints.handles
    return {
        "handle_error": float((v[h] - compiled.targets.detach()).norm(dim=1).max()),
        "edit_error": edit_error(mesh, compiled, v),
        "slippage_residual": slippage_residual(mesh, regions, groups, compiled, v),
        "preserved_error": preserved_error(mesh, groups, compiled, v),
        "inverted_faces": inverted_faces(mesh, v),
        "self_intersections": self_intersections(mesh, v, inside_before),
        "watertight": bool(mesh.to_trimesh(v).is_watertight),
        "triangle_quality_ratio": triangle_quality(mesh.faces, v) / triangle_quality(mesh.faces, p),
    }


def edit_error(mesh: Mesh, compiled: Compiled, v: torch.Tensor) -> float:
    """How far the edited vertices end from the surface the edits ask for: the largest distance (unit
    frame) from one to the tangent plane of the intended surface at the nearest closed-form target,
    so sliding along that surface costs nothing. With 'dense' handles only the margins that edits
    let go of around preserved features are free to differ."""
    if len(compiled.edited) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    intended = compiled.intended.detach()
    shape = mesh.vertices.clone()
    shape[compiled.edited] = intended
    normals = face_area_vectors(mesh.faces, shape)
    at_vertex = torch.zeros_like(shape).index_add_(0, mesh.faces.reshape(-1), normals.repeat_interleave(3, dim=0))
    at_vertex = at_vertex[compiled.edited] / at_vertex[compiled.edited].norm(dim=1, keepdim=True).clamp_min(1e-30)
    _, nearest = cKDTree(intended.numpy()).query(v[compiled.edited].numpy())
    nearest = torch.from_numpy(nearest)
    return float(((v[compiled.edited] - intended[nearest]) * at_vertex[nearest]).sum(dim=1).abs().max())


def _relative_rms(kind: str, pts: torch.Tensor, normals: torch.Tensor) -> float:
    if kind == "plane":
        fit = fit_plane(pts)
        size = float((pts - pts.mean(0)).norm(dim=1).max()) * 2
        return fit.rms / max(size, 1e-12)
    # the closed-form fit (axis from the normals, algebraic circle or sphere): cheap, and where it is
    # not the optimum it only overstates the residual
    fit = fit_cylinder(pts, normals, max_iter=0) if kind == "cylinder" else fit_sphere(pts, max_iter=0)
    return fit.rms / max(fit.radius, 1e-12)


def slippage_residual(mesh: Mesh, regions: list[Region], groups: dict, compiled: Compiled, v: torch.Tensor) -> float:
    """Largest relative RMS refit residual over the primitive regions the variant should keep (all but
    the bulged ones), beyond the region's own residual on the canonical mesh (what the deformation
    added: a region the detector accepted at 1 % on the canonical, a plate's conical side seen as
    small planes, is not counted against the variant; on perfect primitives the two are the same)."""
    normals = face_area_vectors(mesh.faces, v)  # area-weighted: they start each cylinder refit's axis
    rest = face_area_vectors(mesh.faces, mesh.vertices)
    bulged = {id(r) for part in compiled.reshaped for r in groups.get(part, [])}
    worst = 0.0
    total = sum(r.area for r in regions)
    for r in regions:
        if r.kind == "other" or id(r) in bulged or len(r.vertices) < 6 or r.area < 0.002 * total:
            continue
        canonical = _relative_rms(r.kind, mesh.vertices[r.vertices], rest[r.faces])
        worst = max(worst, _relative_rms(r.kind, v[r.vertices], normals[r.faces]) - canonical)
    return worst


def preserved_error(mesh: Mesh, groups: dict, compiled: Compiled, v: torch.Tensor) -> float:
    """Largest relative change of a preserved attribute (0 when the edit set preserves nothing)."""
    p = mesh.vertices
    normals = {"rest": face_area_vectors(mesh.faces, p), "now": face_area_vectors(mesh.faces, v)}
    worst = 0.0
    for name, ids in compiled.preserved.items():
        for r in groups.get(name, []):
            # a part of a region cut at a label (a strip of a tooth's flank) whose refit is not the
            # region's fit has no radius to keep: the shape change of its piece below judges it
            if isinstance(r.fit, CylinderFit) and len(r.vertices) >= 6:
                rest = _radius(r, p, normals["rest"])
                if abs(rest / r.fit.radius - 1) < 0.01:
                    worst = max(worst, abs(_radius(r, v, normals["now"]) / rest - 1))
            elif isinstance(r.fit, SphereFit) and len(r.vertices) >= 6:
                worst = max(worst, abs(fit_sphere(v[r.vertices], max_iter=20).radius / r.fit.radius - 1))
        for piece in mesh.pieces(ids):  # each hole of a set keeps its shape; they may move apart
            worst = max(worst, shape_change(compiled.reference[piece], v[piece]))
    for outer, inner in compiled.kept_widths:  # wall thickness kept by a shift edit
        if outer in groups:
            before = _thickness(groups[outer], groups[inner], p, normals["rest"])
            after = _thickness(groups[outer], groups[inner], v, normals["now"])
            if before:
                worst = max(worst, abs(after / before - 1))
    return worst


def _radius(region: Region, x: torch.Tensor, normals: torch.Tensor) -> float:
    # centred, so that a region moved as a whole refits to the same radius (a narrow strip's fit
    # drifts with where it lies)
    pts = x[region.vertices]
    return fit_cylinder(pts - pts.mean(dim=0), normals[region.faces], max_iter=20).radius


def _thickness(outer, inner, x, normals) -> float | None:
    o, i = dominant_cylinder(outer), dominant_cylinder(inner)
    if o is None or i is None:
        return None
    return abs(_radius(o, x, normals) - _radius(i, x, normals))


def shape_change(rest: torch.Tensor, cur: torch.Tensor) -> float:
    """RMS distance after the best rigid alignment, over the feature's diameter."""
    a, b = rest - rest.mean(0), cur - cur.mean(0)
    u, _, vh = torch.linalg.svd(b.T @ a)
    d = torch.diag(torch.tensor([1.0, 1.0, float(torch.det(u @ vh))], dtype=a.dtype))
    rot = u @ d @ vh
    rms = float((b - a @ rot.T).pow(2).sum(1).mean().sqrt())
    return rms / max(float(a.norm(dim=1).max()) * 2, 1e-12)


DEGENERATE = 1e-8  # a face whose height is below this share of its longest edge has no side (its corners on a line)
# libigl's fast winding numbers take a cluster of triangles as one expansion beyond this many of its radii
# (its default: 2). On the six built-ins' variants and 12 of them folded or pushed through themselves,
# the probes' winding numbers came out at most 0.050 from the exact ones at 1.5 (0.052 at 2, 0.28 at
# 1), no probe on the other side of 0.5, in 38 % less CPU time (58 against 94 ms a built-in's variant,
# a scratch measurement)
WINDING_ACCURACY = 1.5
# A first pass at FIRST_PASS_ACCURACY settles every probe it puts clearly on one side (winding number
# below or above the UNSURE band); only the probes in the band are evaluated again at WINDING_ACCURACY.
# At 1 the first pass came out at most 0.26 from the exact numbers (mug, nut, gear and bracket, each
# also with half of it pushed through the other half), well inside the band's margin of 0.35, and left
# 0-633 of their 2-20 thousand probes unsure; at 0.7 it was 1.1 off. A mug's variant: 20 ms for the
# tree and 34 ms for the first pass against 73 for the probes at WINDING_ACCURACY (CPU, scratch)
FIRST_PASS_ACCURACY, UNSURE = 1.0, (0.15, 0.85)


def _degenerate(faces: torch.Tensor, v: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """(F,) bool: faces of (nearly) no area for their size, whose normal is rounding noise."""
    corners = v[faces]
    longest = (corners - corners.roll(1, dims=1)).norm(dim=2).max(dim=1).values
    return normals.norm(dim=1) <= DEGENERATE * longest**2


def inverted_faces(mesh: Mesh, v: torch.Tensor) -> int:
    """Faces whose normal turned by more than 90 degrees, or that collapsed to zero area; a face that
    has no area on the canonical mesh already (a CAD export's needle) has no side to turn."""
    n0, n1 = face_area_vectors(mesh.faces, mesh.vertices), face_area_vectors(mesh.faces, v)
    area0 = n0.norm(dim=1)
    turned = (n0 * n1).sum(1) <= 1e-12 * area0.pow(2)
    return int((turned & ~_degenerate(mesh.faces, mesh.vertices, n0)).sum())


def self_intersections(mesh: Mesh, v: torch.Tensor, inside_before: np.ndarray | None = None) -> int:
    """Faces the deformation pushed inside the solid: the winding number just outside a face is about 0
    for a surface that does not cross itself, and near 1 where the face has pushed into another part.
    Faces already inside on the canonical mesh (a CAD export's overlapping shells; `inside_before`
    where known) are not counted."""
    before = inside_faces(mesh, mesh.vertices) if inside_before is None else inside_before
    return int((inside_faces(mesh, v) & ~before).sum())


def inside_faces(mesh: Mesh, v: torch.Tensor) -> np.ndarray:
    """(F,) bool: the point just outside each face is inside the surface `v` (winding number over 0.5).
    A face of (nearly) no area, its corners on a line, has no direction outward and is never inside
    (its probe would go wherever the rounding points its normal).

    The winding numbers are libigl's fast ones at WINDING_ACCURACY instead of its default, 2: about
    0 or 1 at every probe, they need no more; most probes are settled by a cheaper first pass (see
    FIRST_PASS_ACCURACY)."""
    import igl

    n = face_area_vectors(mesh.faces, v)
    scale = float((v.max(0).values - v.min(0).values).max())
    probes = np.ascontiguousarray((v[mesh.faces].mean(dim=1) + 1e-4 * scale * n / n.norm(dim=1, keepdim=True).clamp_min(1e-30)).numpy())
    tree = igl.FastWindingNumberBVH()
    tree.init(np.ascontiguousarray(v.numpy()), np.ascontiguousarray(mesh.faces.numpy()))
    w = np.abs(tree.winding_number(probes, FIRST_PASS_ACCURACY))
    unsure = np.flatnonzero((w > UNSURE[0]) & (w < UNSURE[1]))
    if len(unsure):
        w[unsure] = np.abs(tree.winding_number(np.ascontiguousarray(probes[unsure]), WINDING_ACCURACY))
    return (w > 0.5) & ~_degenerate(mesh.faces, v, n).numpy()


def triangle_quality(faces: torch.Tensor, v: torch.Tensor) -> float:
    """Mean triangle quality 4 sqrt(3) area / sum of squared edges (1 for equilateral)."""
    t = v[faces]
    e = torch.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 0] - t[:, 2]], dim=1)
    area = face_area_vectors(faces, v).norm(dim=1) / 2
    q = 4 * np.sqrt(3) * area / e.pow(2).sum(dim=(1, 2)).clamp_min(1e-30)
    return float(q.mean())


def uniform_scaling(mesh: Mesh, compiled: Compiled, frame: ObjectFrame) -> torch.Tensor:
    """Baseline: one scale about the support point, fitted to the handle targets by least squares."""
    p, t = mesh.vertices[compiled.constraints.handles] - frame.origin, compiled.targets - frame.origin
    s = float((p * t).sum() / (p * p).sum().clamp_min(1e-30))
    return frame.origin + s * (mesh.vertices - frame.origin)


def axis_scaling(mesh: Mesh, compiled: Compiled, frame: ObjectFrame) -> torch.Tensor:
    """Baseline: separate scales along the object's axis and across it, fitted by least squares."""
    a = frame.axis
    p, t = mesh.vertices[compiled.constraints.handles] - frame.origin, compiled.targets - frame.origin
    pa, ta = (p @ a)[:, None] * a, (t @ a)[:, None] * a
    pr, tr = p - pa, t - ta
    s_axis = float((pa * ta).sum() / (pa * pa).sum().clamp_min(1e-30))
    s_across = float((pr * tr).sum() / (pr * pr).sum().clamp_min(1e-30))
    d = mesh.vertices - frame.origin
    along = (d @ a)[:, None] * a
    return frame.origin + s_axis * along + s_across * (d - along)


def arap_precompute(mesh: Mesh, compiled: Compiled, iterations: int, energy: str = "default"):
    """Baseline: libigl's ARAP precomputation for the compiled edit set's handles. energy: libigl's
    'default' (spokes and rims on a triangle mesh) or 'spokes', the energy slipdiff's solver runs."""
    import igl

    data = igl.ARAPData()
    data.max_iter = iterations
    data.energy = {"default": igl.ARAP_ENERGY_TYPE_DEFAULT, "spokes": igl.ARAP_ENERGY_TYPE_SPOKES}[energy]
    v = np.ascontiguousarray(mesh.vertices.numpy())
    igl.arap_precomputation(v, np.ascontiguousarray(mesh.faces.numpy()), 3,
                            np.ascontiguousarray(compiled.constraints.handles.numpy().astype(np.int32)), data)
    return data


def arap_solve(data, targets: torch.Tensor, mesh: Mesh) -> np.ndarray:
    """Baseline: libigl's ARAP solve from the rest pose to the handle targets."""
    import igl

    return igl.arap_solve(np.ascontiguousarray(targets.detach().numpy()), data, np.ascontiguousarray(mesh.vertices.numpy()))
