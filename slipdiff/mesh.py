"""Mesh preparation: load any common format, repair to a closed 2-manifold, normalise to the unit box.

`prepare` is the one entry point. It returns a `Mesh` whose vertices live in the *unit frame* (the
bounding box centred at the origin, its largest side 1, as the paper normalises) together with the
`scale` and `offset` that map every result back to the input's own units:
``p_input = p_unit * scale + offset``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
import trimesh

from .cache import cached, code_digest
from .defaults import UP_AXES
from .errors import MeshError
from .se3 import turn_onto

FORMATS = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
DEFAULT_MAX_FACES = 200_000
# A hole is filled without further checks when its perimeter is at most this share of the bbox diagonal.
SMALL_HOLE = 0.1
SLIVER_ASPECT = 6.0  # remesh="auto" remeshes a mesh whose median triangle has a longer longest edge than this
SLIVER = 20.0  # ... or whose triangles of an aspect above this (a fan of needles across a flat face) are
SLIVER_SHARE = 0.02  # ... more than this share of all: a few of them already fold under edits
AUTO_EDGE = 0.02  # ... to this edge length (unit box): finer than the root gap of a gear's teeth
AUTO_MAX_EDGE = 0.05  # else remesh="auto" splits edges longer than this, so that every face has vertices to move


@dataclass
class Mesh:
    """A closed triangle mesh in the unit frame, with the map back to the input's units.

    vertices: (N, 3) float64, unit frame.  faces: (F, 3) int64, outward winding.
    scale, offset: ``p_input = p_unit * scale + offset``.  units: the input's length unit when known
    ("m" for built-in objects), metres per input unit (a number) for a file without a unit, else None.  labels: semantic region name -> vertex ids, for objects
    whose generator knows them.  freeform: labels whose surface is no plane, cylinder or sphere
    (a helical thread), so region detection fits no primitive there.  repairs: what `prepare` changed, in words.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    scale: float = 1.0
    offset: torch.Tensor = field(default_factory=lambda: torch.zeros(3, dtype=torch.float64))
    units: str | float | None = None
    name: str = "mesh"
    category: str | None = None
    labels: dict[str, torch.Tensor] = field(default_factory=dict)
    freeform: tuple[str, ...] = ()
    repairs: list[str] = field(default_factory=list)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def to_input_units(self, points: torch.Tensor) -> torch.Tensor:
        """Map points (..., 3) from the unit frame to the input's frame and units."""
        return points * self.scale + self.offset.to(points)

    def to_trimesh(self, vertices: torch.Tensor | None = None, input_units: bool = False) -> trimesh.Trimesh:
        """This mesh (or the same connectivity with other `vertices`) as a `trimesh.Trimesh`."""
        v = self.vertices if vertices is None else vertices
        if input_units:
            v = self.to_input_units(v)
        return trimesh.Trimesh(v.detach().cpu().numpy(), self.faces.cpu().numpy(), process=False)

    @property
    def watertight(self) -> bool:
        return bool(self.to_trimesh().is_watertight)

    def pieces(self, ids: torch.Tensor) -> list[torch.Tensor]:
        """Connected components of the vertex set `ids` along mesh edges (each hole of a set of holes)."""
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components

        inside = torch.zeros(self.num_vertices, dtype=torch.bool)
        inside[ids] = True
        e = self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        e = e[inside[e].all(dim=1)].numpy()
        n = self.num_vertices
        _, label = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
        label = torch.from_numpy(label)[ids]
        return [ids[label == k] for k in torch.unique(label)]

    def boundary_edges(self, faces: torch.Tensor) -> torch.Tensor:
        """Edges (E, 2) that the faces `faces` (ids) use once: where that patch ends or meets the rest."""
        f = self.faces[faces]
        edges = torch.sort(torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), dim=1).values
        unique, count = torch.unique(edges, dim=0, return_counts=True)
        return unique[count == 1]

    def grown(self, mask: torch.Tensor, rings: int) -> torch.Tensor:
        """The vertex mask plus its neighbours up to `rings` edges away."""
        out = mask.clone()
        for _ in range(rings):
            touched = out[self.faces].any(dim=1)
            out[self.faces[touched].reshape(-1)] = True
        return out


def face_area_vectors(faces: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Per face (F, 3) of vertices v (..., N, 3): its outward normal times twice its area (..., F, 3)."""
    a, b, c = (v[..., faces[:, k], :] for k in range(3))
    return torch.linalg.cross(b - a, c - a, dim=-1)


def prepare(
    source,
    *,
    name: str | None = None,
    max_faces: int = DEFAULT_MAX_FACES,
    target_faces: int | None = None,
    max_edge: float | None = None,
    max_hole: float = SMALL_HOLE,
    remesh: float | str | None = "auto",
) -> Mesh:
    """Load `source` and make it a closed, consistently wound mesh in the unit frame.

    source: a path (OBJ, STL, PLY, OFF, GLB/GLTF), a `trimesh.Trimesh`, or a ``(vertices, faces)`` pair.
    max_faces: larger inputs (dense scans) are decimated to this many faces.
    target_faces: decimate to this many faces regardless.
    max_edge: split edges longer than this (unit-frame length), so that long CAD triangles get
        interior vertices for deformation.
    max_hole: holes whose perimeter is at most this share of the bbox diagonal are filled; larger
        ones only where another part of the mesh covers the cap (a can and its lid).
    remesh: remesh isotropically to this edge length (unit frame), creases kept: for CAD exports
        whose sliver triangles (a flat face fanned from its holes) fold under edits. "auto" (the
        default) does so, to AUTO_EDGE, when the median triangle is a sliver (longest edge squared
        over twice the area above SLIVER_ASPECT; an equilateral triangle has 1.15), or when more than
        SLIVER_SHARE of the triangles are needles (aspect above SLIVER), and else splits edges
        longer than `max_edge` or AUTO_MAX_EDGE (a cup's wall made of tall triangles from rim to
        foot has no vertex halfway up for a bulge to move); None: never (and `max_edge` as given).
    Raises `MeshError` naming the problem when the input cannot be made a closed solid.
    """
    tm, label = _load(source)
    repairs: list[str] = []
    tm = _clean(tm, repairs)
    tm = _close(tm, repairs, max_hole)
    limit = target_faces or (max_faces if len(tm.faces) > max_faces else None)
    if limit:
        tm = _decimate(tm, limit, repairs)
    lo, hi = tm.bounds
    offset = (lo + hi) / 2.0
    scale = float((hi - lo).max())
    unit = trimesh.Trimesh((tm.vertices - offset) / scale, tm.faces, process=False)
    if remesh == "auto":
        aspect = triangle_aspects(unit)
        remesh = AUTO_EDGE if np.median(aspect) > SLIVER_ASPECT or (aspect > SLIVER).mean() > SLIVER_SHARE else None
        max_edge = max_edge or AUTO_MAX_EDGE
    elif isinstance(remesh, str):
        raise MeshError(f"remesh must be an edge length, 'auto' or None, not {remesh!r}")
    if remesh:  # even triangles: splitting edges first would only make more of them
        unit = _remesh(unit, remesh, repairs)
    elif max_edge:
        unit = _refine(unit, max_edge, repairs)
    return Mesh(
        vertices=torch.tensor(np.array(unit.vertices), dtype=torch.float64),
        faces=torch.tensor(np.array(unit.faces), dtype=torch.int64),
        scale=scale,
        offset=torch.as_tensor(offset, dtype=torch.float64),
        name=name or label,
        repairs=repairs,
    )


def _load(source) -> tuple[trimesh.Trimesh, str]:
    if isinstance(source, trimesh.Trimesh):
        return source.copy(), "mesh"
    if isinstance(source, (tuple, list)) and len(source) == 2:
        v, f = (np.asarray(x) for x in source)
        if v.ndim != 2 or v.shape[-1] != 3 or f.ndim != 2 or f.shape[-1] != 3:
            raise MeshError(f"vertices must be (N, 3) and faces (F, 3); got {v.shape} and {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise MeshError("faces index vertices that do not exist; check the face array")
        return trimesh.Trimesh(v.astype(np.float64), f.astype(np.int64), process=False), "mesh"
    path = Path(os.fspath(source))
    if not path.exists():
        raise MeshError(f"{path}: no such file; give a mesh file ({', '.join(FORMATS)}) or a built-in object name")
    if path.suffix.lower() not in FORMATS:
        raise MeshError(f"{path}: unsupported format {path.suffix!r}; use one of {', '.join(FORMATS)}")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: the file is empty")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for unreadable bytes
        raise MeshError(f"{path}: not a readable {path.suffix[1:].upper()} mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: the file holds no triangles")
    return loaded, path.stem


def _clean(tm: trimesh.Trimesh, repairs: list[str]) -> trimesh.Trimesh:
    """Check the numbers, merge duplicate vertices (texture seams too), drop bad faces."""
    v = np.asarray(tm.vertices, dtype=np.float64)
    if len(tm.faces) == 0:
        raise MeshError("the mesh has no faces")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} vertices have NaN or infinite coordinates; fix or remove them in the source file")
    n = len(v)
    # Merge by position alone (split texture seams of OBJ files join too), within a millionth of the
    # bbox diagonal so that float32 round-off (STL) merges as well.
    v, faces = _merge_close(v, np.asarray(tm.faces, dtype=np.int64), 1e-6 * float(np.linalg.norm(np.ptp(v, axis=0))))
    tm = trimesh.Trimesh(v, faces, process=False)
    tm.remove_unreferenced_vertices()
    if len(tm.vertices) < n:
        repairs.append(f"merged {n - len(tm.vertices)} duplicate vertices")
    tm = _split_needles(tm, repairs)
    for what, mask in (("degenerate", trimesh.Trimesh.nondegenerate_faces), ("duplicate", trimesh.Trimesh.unique_faces)):
        keep = mask(tm)
        dropped = int((~keep).sum())
        if dropped:
            tm.update_faces(keep)
            repairs.append(f"removed {dropped} {what} faces")
    tm.remove_unreferenced_vertices()
    if len(tm.faces) == 0:
        raise MeshError("every face is degenerate (zero area); the mesh has no surface")
    return tm


def _split_needles(tm: trimesh.Trimesh, repairs: list[str], rounds: int = 8) -> trimesh.Trimesh:
    """Zero-area triangles with three distinct corners on a line (CAD exports have them): split the
    neighbour across the long edge at the middle corner and drop the needle. Dropping the needle alone
    would open a slit that no cap can close; this keeps a closed surface closed and the shape exact."""
    v, faces = np.asarray(tm.vertices), np.asarray(tm.faces)
    split = 0
    for _ in range(rounds):
        flat = ~trimesh.Trimesh(v, faces, process=False).nondegenerate_faces()
        needles = [i for i in np.nonzero(flat)[0] if len(set(faces[i].tolist())) == 3]
        if not needles:
            break
        owner = {(int(a), int(b)): i for i, f in enumerate(faces) for a, b in zip(f, np.roll(f, -1))}
        drop, new = set(), []
        for i in needles:
            f = faces[i]
            k = int(np.argmax(np.linalg.norm(v[np.roll(f, -1)] - v[f], axis=1)))  # the long edge f[k] -> f[k+1]
            a, c, b = (int(f[(k + m) % 3]) for m in range(3))
            j = owner.get((c, a))
            if j is None or i in drop or j in drop:
                continue
            d = next(int(x) for x in faces[j] if x not in (a, c))
            drop |= {i, j}
            new += [[c, b, d], [b, a, d]]
        if not new:
            break
        faces = np.vstack([np.delete(faces, sorted(drop), axis=0), np.array(new, dtype=faces.dtype)])
        split += len(new) // 2
    if not split:
        return tm
    repairs.append(f"split {split} zero-area triangles into their neighbours")
    return trimesh.Trimesh(v, faces, process=False)


def _merge_close(v: np.ndarray, faces: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Join vertices closer than `tol` (KD-tree pairs, then connected groups) and re-index faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(v).query_pairs(max(tol, 1e-300), output_type="ndarray")
    if len(pairs) == 0:
        return v, faces
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    _, group = connected_components(graph, directed=False)
    first = np.full(group.max() + 1, len(v))
    np.minimum.at(first, group, np.arange(len(v)))
    return v, first[group][faces]


def _close(tm: trimesh.Trimesh, repairs: list[str], max_hole: float) -> trimesh.Trimesh:
    """Fix winding, fill holes, union overlapping parts; raise when no closed solid comes out."""
    edges = tm.edges_sorted
    _, counts = np.unique(edges, axis=0, return_counts=True)
    nonmanifold = int((counts > 2).sum())
    if nonmanifold:
        raise MeshError(
            f"{nonmanifold} non-manifold edges (shared by more than two faces); "
            "separate the touching parts or remesh the model before using it"
        )
    # trimesh's split() quietly fills one-triangle holes; take components ourselves so every fill is reported
    groups = trimesh.graph.connected_components(tm.face_adjacency, nodes=np.arange(len(tm.faces)), min_len=1)
    parts = [tm.submesh([g], append=True, repair=False) for g in groups]
    diag = float(np.linalg.norm(tm.extents))
    closed = []
    for part in parts:
        trimesh.repair.fix_winding(part)
        closed.append(part)
    filled = []
    for i, part in enumerate(closed):
        others = [p for j, p in enumerate(closed) if j != i]
        filled.append(_fill_holes(part, others, diag * max_hole, repairs))
    if len(filled) > 1:
        merged = _union(filled)
        repairs.append(f"joined {len(filled)} parts by boolean union")
    else:
        merged = filled[0]
    with np.errstate(invalid="ignore", divide="ignore"):  # trimesh divides by the volume for the centre of mass
        trimesh.repair.fix_normals(merged)
    if not merged.is_watertight:
        raise MeshError("repair did not give a closed mesh; remesh the model (e.g. in MeshLab) and try again")
    if merged.volume <= 1e-12 * diag**3:
        raise MeshError("the mesh encloses no volume (flat or single-sheet); give a solid object")
    return merged


def _boundary_loops(part: trimesh.Trimesh) -> list[np.ndarray]:
    """Ordered vertex loops along open edges, oriented like the faces that own them."""
    directed = part.edges  # (3F, 2) in face winding
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    open_edges = directed[counts[inverse.ravel()] == 1]
    if len(open_edges) == 0:
        return []
    nxt: dict[int, int] = {}
    for a, b in open_edges:
        if a in nxt:
            raise MeshError("the mesh has a boundary that touches itself (a pinched hole); remesh the model")
        nxt[int(a)] = int(b)
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            if v not in nxt:
                raise MeshError("the mesh has an open boundary that does not close into a loop; remesh the model")
            v = nxt[v]
        loops.append(np.array(loop))
    return loops


def _fill_holes(part, others, small: float, repairs: list[str]) -> trimesh.Trimesh:
    """Cap each boundary loop with a fan, where the cap restores the shape rather than changes it.

    A loop is capped when it is small, when the faces around it are tangent to the cap (a hole in a
    flat or gently curved wall), or when another part closes it (an open can and its lid). An open
    cup's rim is none of these, so it is refused instead of being filled into a solid cylinder.
    """
    loops = _boundary_loops(part)
    if not loops:
        return part
    verts = [np.asarray(part.vertices)]
    faces = [np.asarray(part.faces)]
    n = len(part.vertices)
    edge_face = {tuple(e): f for e, f in zip(part.edges.tolist(), np.repeat(np.arange(len(part.faces)), 3))}
    other_loops = [lp for o in others for lp in (o.vertices[l] for l in _boundary_loops(o))]
    for loop in loops:
        pts = part.vertices[loop]
        nxt = np.roll(pts, -1, axis=0)
        perimeter = float(np.linalg.norm(pts - nxt, axis=1).sum())
        centre = pts.mean(axis=0)
        if perimeter > small and not (
            _tangent(part, loop, edge_face, pts, nxt) or _covered(centre, others, other_loops, small)
        ):
            raise MeshError(
                f"the mesh is open: a hole of {len(loop)} edges and perimeter {perimeter:.4g} is too large to "
                "close without changing the shape; close it in a modelling tool, or give a solid (thick-walled) model"
            )
        # Fan around the hole's centroid, wound against the boundary so the cap faces outwards.
        verts.append(centre[None])
        faces.append(np.column_stack([np.roll(loop, -1), loop, np.full(len(loop), n)]))
        n += 1
    repairs.append(f"filled {len(loops)} holes ({sum(len(l) for l in loops)} boundary edges)")
    out = trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)
    trimesh.repair.fix_winding(out)
    return out


def _tangent(part, loop, edge_face, pts, nxt, min_cos: float = 0.9) -> bool:
    """Whether the faces along a loop lie (nearly) in the loop's own plane."""
    cap_normal = np.cross(pts, nxt).sum(axis=0)  # Newell's method
    norm = np.linalg.norm(cap_normal)
    if norm == 0:
        return False
    owners = [edge_face[(int(a), int(b))] for a, b in zip(loop, np.roll(loop, -1))]
    cos = np.abs(part.face_normals[owners] @ (cap_normal / norm))
    return bool(cos.min() > min_cos)


def _covered(point: np.ndarray, others, other_loops, tol: float) -> bool:
    """Whether another part closes a hole: its cap lies inside that part, or the part meets the hole's rim."""
    import igl

    for loop in other_loops:
        if np.linalg.norm(loop.mean(axis=0) - point) < 0.1 * tol:
            return True
    for other in others:
        w = igl.winding_number(
            np.ascontiguousarray(other.vertices, dtype=np.float64),
            np.ascontiguousarray(other.faces, dtype=np.int64),
            point[None].astype(np.float64),
        )
        if abs(float(np.asarray(w).ravel()[0])) > 0.4:
            return True
    return False


def _to_manifold(tm: trimesh.Trimesh):
    import manifold3d

    m = manifold3d.Manifold(
        manifold3d.Mesh64(vert_properties=np.asarray(tm.vertices, np.float64), tri_verts=np.asarray(tm.faces, np.uint32))
    )
    if m.status() != manifold3d.Error.NoError:
        raise MeshError(f"the mesh is not a closed manifold after repair ({m.status().name}); remesh the model")
    return m


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    import manifold3d

    for p in parts:
        trimesh.repair.fix_normals(p)
    out = manifold3d.Manifold.batch_boolean([_to_manifold(p) for p in parts], manifold3d.OpType.Add).to_mesh64()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts, np.int64), process=False)


def _decimate(tm: trimesh.Trimesh, faces: int, repairs: list[str]) -> trimesh.Trimesh:
    """Edge-collapse decimation (libigl's, which keeps a closed manifold closed)."""
    import igl

    before = len(tm.faces)
    if faces >= before:
        return tm
    v, f, _, _ = igl.decimate(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64), int(faces))
    out = trimesh.Trimesh(v, f, process=False)
    if not out.is_watertight:
        raise MeshError(f"decimation of {before} faces to {faces} broke the surface; pass a larger face budget")
    repairs.append(f"decimated from {before} to {len(out.faces)} faces")
    return out


def _refine(tm: trimesh.Trimesh, max_edge: float, repairs: list[str]) -> trimesh.Trimesh:
    """Split edges longer than `max_edge` (manifold3d keeps the surface closed and the shape exact)."""
    before = len(tm.vertices)
    out = _to_manifold(tm).refine_to_length(max_edge).to_mesh64()
    refined = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts, np.int64), process=False)
    if len(refined.vertices) > before:
        repairs.append(f"split long edges: {before} -> {len(refined.vertices)} vertices")
    return refined


def fewer_faces(vertices: np.ndarray, faces: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` triangles over the same `vertices` that look the same: MeshLab's quadric edge
    collapse (pymeshlab) with every kept vertex one of the input's, so the result also draws every
    variant of the mesh (deformed vertices, the same vertex order) without decimating it again. For
    pictures and cameras, which show no more detail than this. Kept on disk (`cache.cached`): it
    takes about 0.4 s for a built-in, and a run asks for each object's pictures and cameras."""
    if len(faces) <= limit:
        return np.asarray(faces)
    vertices, faces = np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)
    key = (vertices.round(9).tobytes() + faces.tobytes() + repr((limit, metadata.version("pymeshlab"))).encode()
           + code_digest(sys.modules[__name__]))
    return cached("fewer_faces", f"{len(faces)}-{limit}", key, lambda: _collapse_edges(vertices, faces, limit))


def _collapse_edges(vertices: np.ndarray, faces: np.ndarray, limit: int) -> np.ndarray:
    import pymeshlab
    from scipy.spatial import cKDTree

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)))
    # every option given (see `remesh`); optimalplacement=False keeps the input's vertices
    meshes.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(limit), targetperc=0.0, qualitythr=0.3, preserveboundary=False, boundaryweight=1.0,
        preservenormal=True, preservetopology=True, optimalplacement=False, planarquadric=True, planarweight=0.001,
        qualityweight=False, autoclean=True, selected=False)
    kept = meshes.current_mesh()
    _, index = cKDTree(vertices).query(kept.vertex_matrix())
    return index[kept.face_matrix()]


def remesh(tm: trimesh.Trimesh, edge: float) -> trimesh.Trimesh:
    """Isotropic remeshing (MeshLab's explicit remeshing, pymeshlab) to `edge`, keeping creases sharper
    than 30 degrees; the vertices stay on the input surface, the triangles come out near equilateral."""
    import pymeshlab

    if not edge > 0:
        raise MeshError(f"remesh edge length must be > 0, got {edge}")
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int32)))
    # every option given: one left to its default is read from uninitialised memory in this build, and
    # the result then depended on the path pymeshlab is installed at (the arm: 2,774 to 2,829 vertices)
    meshes.meshing_isotropic_explicit_remeshing(
        iterations=10, adaptive=False, selectedonly=False, targetlen=pymeshlab.PureValue(float(edge)), featuredeg=30.0,
        checksurfdist=True, maxsurfdist=pymeshlab.PercentageValue(1.0), splitflag=True, collapseflag=True,
        swapflag=True, smoothflag=True, reprojectflag=True)
    m = meshes.current_mesh()
    out = trimesh.Trimesh(m.vertex_matrix(), m.face_matrix().astype(np.int64), process=False)
    if not out.is_watertight:
        raise MeshError(f"remeshing to edge length {edge:g} opened the surface; try a smaller edge length")
    return out


def _remesh(tm: trimesh.Trimesh, edge: float, repairs: list[str]) -> trimesh.Trimesh:
    aspect = triangle_aspects(tm)
    out = remesh(tm, edge)
    repairs.append(f"remeshed isotropically to edge {edge:g} (median triangle aspect {np.median(aspect):.1f}, "
                   f"{100 * (aspect > SLIVER).mean():.1f} % needles): {len(tm.vertices)} -> {len(out.vertices)} vertices")
    return out


def triangle_aspects(tm: trimesh.Trimesh) -> np.ndarray:
    """Per triangle, longest edge squared / (2 area): 1.15 equilateral, large for slivers."""
    t = np.asarray(tm.vertices)[np.asarray(tm.faces)]
    longest = np.square(t - t[:, [1, 2, 0]]).sum(axis=2).max(axis=1)
    return longest / np.maximum(2 * np.asarray(tm.area_faces), 1e-300)


def turned_upright(mesh: Mesh, up: str = "z") -> Mesh:
    """`mesh` turned so that the axis `up` of its file ("y": most OBJ and glTF exports) points up, +z,
    as slipdiff's table does; the same mesh for "z". A y-up cup read as z-up lies on its side."""
    if up not in UP_AXES:
        raise MeshError(f"{mesh.name}: up axis {up!r} is not one of {', '.join(UP_AXES)}")
    if up == "z":
        return mesh
    u = torch.zeros(3, dtype=mesh.vertices.dtype)
    u["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
    turn = turn_onto(u, torch.tensor([0.0, 0.0, 1.0], dtype=u.dtype))
    turned = replace(mesh, vertices=mesh.vertices @ turn.T)
    turned.repairs = mesh.repairs + [f"turned so that its {up} axis points up (up={up})"]
    return turned
