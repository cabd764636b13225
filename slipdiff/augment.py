"""Shape variants of one mesh: edit sets compiled, solved in batches that share a factorisation, scored.

`augment` is what `slipdiff augment` and the main job call; each `Variant` carries its vertices (same
order and faces as the canonical mesh: vertex i of every variant corresponds to vertex i of the
canonical), its local frames, its edit set and its quality figures.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import torch
from tqdm import tqdm

from .deform import ITERATIONS, TOL, SlippageSolver
from .devices import resolve_device
from .edits import Compiled, EditError, EditSet, compile_edits
from .roles import name_regions, object_frame
from .mesh import Mesh
from .presets import preset
from .quality import inside_faces, quality
from .regions import Region, cached_regions


COPY_TOLERANCE = 0.002  # a variant none of whose vertices moved more than this (of the object's size) is a copy


@dataclass
class Variant:
    edit_set: EditSet
    vertices: torch.Tensor  # (N, 3) unit frame
    rotations: torch.Tensor  # (N, 3, 3) local frames of the deformation
    iterations: int
    residual: float
    converged: bool
    figures: dict = field(default_factory=dict)
    copy: str | None = None  # why the variant is the canonical shape over again (see COPY_TOLERANCE), or None

    @property
    def problem(self) -> str | None:
        """Why the variant is no valid shape (its surface folds over or runs into itself), or None."""
        inverted, inside = self.figures.get("inverted_faces", 0), self.figures.get("self_intersections", 0)
        if inverted or inside:
            return (f"edit set {self.edit_set.name!r} folds the surface over or makes it intersect itself "
                    f"({inverted} inverted faces, {inside} faces inside the solid); use milder values")
        return None

    def summary(self) -> dict:
        return {**self.edit_set.to_dict(), "iterations": self.iterations, "residual": self.residual,
                "converged": self.converged, **self.figures}


@dataclass
class Augmentation:
    """Everything `augment` worked out for one mesh, reusable for more variants."""

    mesh: Mesh
    regions: list[Region]
    groups: dict
    frame: object
    variants: list[Variant]
    # edit sets that made no variant (changed nothing, or folded the surface): {"edit_set", "reason", "replaced_by"}
    dropped: list[dict] = field(default_factory=list)
    handles: str = "dense"  # the handle mode the variants were compiled with (`edits.compile_edits`)


def augment(mesh: Mesh, edit_sets: list[EditSet] | None = None, *, category: str | None = None,
            variants: int | None = None, seed: int = 0, iterations: int = ITERATIONS, tol: float = TOL,
            mode: str = "slippage", regions: list[Region] | None = None, score: bool = True,
            compile: bool = False, device="cpu", progress: bool = False, handles: str = "dense") -> Augmentation:
    """Make variants of `mesh` from `edit_sets` (default: the category's preset).

    variants: how many of the edit sets to make (a seeded sample when fewer than the preset has).
    An edit set whose result moves no vertex by more than COPY_TOLERANCE of the object's size, or (with
    score) folds the surface over or makes it intersect itself (`Variant.problem`), is no variant: it
    is listed in `dropped` with the reason (the edits that found nothing to move, or the faces), and
    the next edit set of the sample's order is made instead (while there are edit sets left).
    mode: 'slippage' or 'arap'. Variants whose edit sets share handles and regions are solved together.
    compile: torch.compile the solver's local step (pays off from a few dozen variants).
    device: where the solver runs ("auto", "cpu", "cuda"; see `slipdiff.devices`); the variants come
    back on the CPU. handles: 'dense' or 'sections', which vertices the edits pin (`edits.compile_edits`).
    """
    regions = regions if regions is not None else cached_regions(mesh)
    groups = name_regions(mesh, regions, category or mesh.category)
    frame = object_frame(mesh, groups, regions)
    if edit_sets is None:
        edit_sets = preset(category or mesh.category or "", set(groups))
    if variants is not None and variants > len(edit_sets):
        raise EditError(f"asked for {variants} variants, but there are {len(edit_sets)} edit sets; ask for at most "
                        f"{len(edit_sets)} or pass more edit sets")
    spare: list[EditSet] = []
    if variants is not None and variants < len(edit_sets):
        chosen = random.Random(seed).sample(list(edit_sets), variants)
        spare = random.Random(seed + 1).sample([e for e in edit_sets if e not in chosen], len(edit_sets) - variants)
        edit_sets = chosen
    # one solver cache for the first sets and the ones drawn in place of dropped ones
    options = dict(iterations=iterations, tol=tol, mode=mode, score=score, compile=compile, device=device, progress=progress,
                   handles=handles, solvers={})
    made, dropped = [], []
    while edit_sets:
        found = 0
        for v in solve_edit_sets(mesh, regions, groups, frame, edit_sets, **options):
            reason = v.copy or v.problem
            if reason is None:
                made.append(v)
                continue
            dropped.append({"edit_set": v.edit_set.name, "reason": reason,
                           "replaced_by": spare[found].name if found < len(spare) else None})
            found += 1
        edit_sets, spare = spare[:found], spare[found:]
    return Augmentation(mesh, regions, groups, frame, made, dropped, handles)


def solve_edit_sets(mesh: Mesh, regions: list[Region], groups: dict, frame, edit_sets: list[EditSet], *,
                    iterations: int = ITERATIONS, tol: float = TOL, mode: str = "slippage", score: bool = True,
                    compile: bool = False, progress: bool = False, solvers: dict | None = None,
                    dtype: torch.dtype = torch.float64, device="cpu", handles: str = "dense") -> list[Variant]:
    """Compile and solve edit sets; those that share handles and regions are solved together, by one
    factorisation. solvers: a cache {constraint key: SlippageSolver} kept between calls (an
    `Augmenter` keeps one), so a handle set is factorised once; dtype and device: the solver's (the
    vertices come back in float64, on the CPU)."""
    solvers = {} if solvers is None else solvers
    device = resolve_device(device)
    compiled = [compile_edits(mesh, regions, groups, frame, es, handles=handles) for es in edit_sets]
    batches: dict[tuple, list[int]] = {}
    for k, c in enumerate(compiled):
        batches.setdefault(c.constraints.key(), []).append(k)
    out: list[Variant | None] = [None] * len(compiled)
    inside_before = inside_faces(mesh, mesh.vertices) if score else None
    bar = tqdm(total=len(compiled), desc=f"deform {mesh.name}", disable=not progress)
    for key, members in batches.items():
        if (key, mode, dtype, device) not in solvers:
            solvers[key, mode, dtype, device] = SlippageSolver(mesh.vertices, mesh.faces, compiled[members[0]].constraints,
                                                               mode=mode, compile=compile, dtype=dtype, device=device)
        result = solvers[key, mode, dtype, device].solve(torch.stack([compiled[k].targets for k in members]),
                                                         iterations=iterations, tol=tol)
        vertices, rotations = result.vertices.double().cpu(), result.rotations.double().cpu()  # once per batch
        for b, k in enumerate(members):
            v = Variant(compiled[k].edit_set, vertices[b], rotations[b], int(result.iterations[b]),
                        float(result.residual[b]), bool(result.converged[b]))
            v.copy = _copy_reason(mesh, compiled[k], v.vertices)
            if score:
                v.figures = quality(mesh, regions, groups, compiled[k], v.vertices, inside_before)
            out[k] = v
            bar.update(1)
    bar.close()
    return out


def _copy_reason(mesh: Mesh, compiled: Compiled, vertices: torch.Tensor) -> str | None:
    """Why a solved shape is the canonical one over again (no vertex moved COPY_TOLERANCE), or None."""
    largest = float((vertices.detach() - mesh.vertices).norm(dim=1).max())
    if largest >= COPY_TOLERANCE:
        return None
    idle = [f"{edit} ({count} vertices) moves them at most {move:.2%} of the object's size"
            for edit, (count, move) in compiled.moves.items() if move < COPY_TOLERANCE]
    why = "; ".join(idle) if idle else "its edits undo one another or are held back by preserved features"
    return (f"edit set {compiled.edit_set.name!r} moves no vertex by more than {largest:.2%} of the object's size "
            f"(a copy of the canonical shape, not a variant): {why}")


def compile_all(aug: Augmentation) -> list[Compiled]:
    """The compiled edit sets of an augmentation's variants (for baselines on the same edits)."""
    return [compile_edits(aug.mesh, aug.regions, aug.groups, aug.frame, v.edit_set, handles=aug.handles) for v in aug.variants]


def write_variants(aug: Augmentation, out) -> dict:
    """Write canonical.ply, variant_NNN.ply (input units, canonical vertex order and faces),
    variants.json and variants.png into `out`; every file is written atomically."""
    import json
    from pathlib import Path

    from .atomic import write_atomic as atomic
    from .mesh import fewer_faces
    from .render import PICTURE_FACES, save_panels

    out = Path(out)

    mesh = aug.mesh
    atomic(out / "canonical.ply", lambda p: mesh.to_trimesh(input_units=True).export(p, file_type="ply"))
    entries = []
    for k, v in enumerate(aug.variants):
        name = f"variant_{k:03d}.ply"
        atomic(out / name, lambda p, v=v: mesh.to_trimesh(v.vertices, input_units=True).export(p, file_type="ply"))
        entries.append({"file": name, **v.summary()})
    atomic(out / "variants.json", lambda p: Path(p).write_text(json.dumps(entries, indent=2)))
    faces = fewer_faces(mesh.vertices.numpy(), mesh.faces.numpy(), PICTURE_FACES)  # the variants share them
    panels = [{"vertices": mesh.vertices.numpy(), "faces": faces, "colours": "#b0b0b0", "title": "canonical"}]
    panels += [{"vertices": v.vertices.detach().numpy(), "faces": faces, "colours": "#4c72b0",
                "title": v.edit_set.name[:34]} for v in aug.variants]
    atomic(out / "variants.png", lambda p: save_panels(panels, p, columns=5, title=f"{mesh.name}: {len(aug.variants)} variants"))
    return {"canonical": str(out / "canonical.ply"), "variants": len(entries), "json": str(out / "variants.json")}
