"""Deformation speed and quality. Last line: one JSON object.

Speed: the built-in mug (about 10k vertices), 24 radial variants sharing one handle set, all in one
run against libigl's ARAP with the same handles and targets, with the energy slipdiff runs (spokes)
and with libigl's default for triangle meshes (spokes and rims):
- the default path, the solver `augment` and the main job run (slippage mode, Anderson acceleration,
  float64, eager, their iteration cap and tolerance), eager and with `compile=True` (its one-off
  compile reported as setup), against libigl with the same final residual: each variant (every
  LIBIGL_EVERY-th of the batch) iterated until an iteration moves no vertex by more than the default
  tolerance times the largest move from rest, the criterion the default path stops at, or LIBIGL_CAP
  iterations (then the speedup is a lower bound) (`speedup_default`); and against libigl at the
  iteration count the default path took (`speedup_default_same_iterations`: the cost per iteration);
- plain local/global iterations at a fixed count (ITERATIONS) in both: ARAP mode (the same algorithm
  and energy as libigl's spokes) eager, compiled, float32, and the slippage solver.
Time against vertex count on the mug at about 1k, 10k and 100k vertices. Convergence: how far the
default path ends from the shape 400 iterations reach, over every built-in's preset. Quality: every preset of every built-in object and of
the real meshes, with uniform scaling, axis-aligned scaling and libigl ARAP on the same edits.

Run: python benchmarks/deform.py [--quick | --quality]   (--quick: speed and convergence only; --quality: the quality table only)
"""

from __future__ import annotations

import inspect
import json
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from slipdiff import BUILTINS, detect_regions, load_builtin, prepare
from slipdiff.augment import augment, compile_all, solve_edit_sets
from slipdiff.deform import SlippageSolver
from slipdiff.edits import EditSet, Radial, compile_edits
from slipdiff.roles import name_regions, object_frame
from slipdiff.presets import preset
from slipdiff.quality import arap_precompute, arap_solve, axis_scaling, quality, uniform_scaling

warnings.filterwarnings("ignore")
# every mesh size, batch size, dtype and mode compiles the local step anew; past torch's default of 8
# compiles per function it would fall back to eager without a word, and the timings would mix the two
torch._dynamo.config.recompile_limit = 256
ITERATIONS = 20
LIBIGL_EVERY, LIBIGL_CAP = 6, 3000  # libigl to convergence: every 6th variant, at most 3000 iterations each
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def radial_batch(mesh, variants=24):
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, "container")
    frame = object_frame(mesh, groups, regions)
    scales = np.linspace(0.85, 1.15, variants)
    sets = [EditSet(f"r{s:.3f}", (Radial("wall", float(s)), Radial("inner_wall", float(s), shift_of="wall"))) for s in scales]
    return [compile_edits(mesh, regions, groups, frame, es) for es in sets]


DEFAULTS = inspect.signature(solve_edit_sets).parameters  # what augment() and the main job run


def time_ours(mesh, compiled, mode, dtype=torch.float64, compile=False, accelerate=False, iterations=ITERATIONS, tol=0.0):
    """(setup seconds, solve seconds, mean iterations per variant) for all variants at once (eager,
    a variant leaves the batch when it converges); a compiled solver is warmed up first. accelerate off: plain local/global iterations, the same
    algorithm libigl runs."""
    t = time.perf_counter()
    solver = SlippageSolver(mesh.vertices, mesh.faces, compiled[0].constraints, mode=mode, dtype=dtype, compile=compile)
    targets = torch.stack([c.targets for c in compiled])
    if compile:
        solver.solve(targets, iterations=2, tol=0, accelerate=accelerate)  # the one-off compile
    setup = time.perf_counter() - t
    t = time.perf_counter()
    result = solver.solve(targets, iterations=iterations, tol=tol, accelerate=accelerate)
    return setup, time.perf_counter() - t, float(result.iterations.double().mean())


def time_libigl(mesh, compiled, iterations, energy):
    """(setup seconds, solve seconds) of libigl's ARAP, one variant after the other."""
    t = time.perf_counter()
    data = arap_precompute(mesh, compiled[0], iterations, energy)
    setup = time.perf_counter() - t
    t = time.perf_counter()
    for c in compiled:
        arap_solve(data, c.targets, mesh)
    return setup, time.perf_counter() - t


def time_libigl_converged(mesh, compiled, tol, cap):
    """libigl's ARAP (spokes) one iteration at a time until the default path's stopping criterion holds
    (an iteration moves no vertex by more than tol times the largest move from rest) or `cap`
    iterations: mean solve seconds per variant, iterations per variant, how many converged. One call
    of k iterations and k calls of one give the same result and time (checked), so only the solve
    calls are timed, not the test."""
    import igl

    data = arap_precompute(mesh, compiled[0], 1, "spokes")
    rest = np.ascontiguousarray(mesh.vertices.numpy())
    seconds, iterations, converged = 0.0, [], 0
    for c in compiled:
        bc, x = np.ascontiguousarray(c.targets.numpy()), rest.copy()
        for k in range(1, cap + 1):
            t = time.perf_counter()
            x_new = igl.arap_solve(bc, data, x)
            seconds += time.perf_counter() - t
            step, reach = np.abs(x_new - x).max(), np.abs(x_new - rest).max()
            x = x_new
            if step < tol * reach + 1e-13:
                converged += 1
                break
        iterations.append(k)
    return {"s_per_variant": seconds / len(compiled), "iterations": iterations, "converged": converged,
            "variants": len(compiled), "cap": cap}


def speed():
    mug = load_builtin("mug")
    compiled = radial_batch(mug)
    time_ours(mug, compiled[:2], "arap")  # warm-up
    n = len(compiled)
    runs = {}
    cap, tol = DEFAULTS["iterations"].default, DEFAULTS["tol"].default
    for label, comp in (("default", False), ("default_compiled", True)):
        setup, solve, used = time_ours(mug, compiled, DEFAULTS["mode"].default, DEFAULTS["dtype"].default, comp,
                                       True, cap, tol)
        runs[label] = {"s_per_variant": solve / n, "setup_s": setup, "iterations": used}
    used = round(runs["default"]["iterations"])  # libigl runs each variant as many iterations as ours took on average
    for label, mode, dtype, comp in (("arap_eager_f64", "arap", torch.float64, False),
                                     ("arap_compiled_f64", "arap", torch.float64, True),
                                     ("arap_compiled_f32", "arap", torch.float32, True),
                                     ("slippage_eager_f64", "slippage", torch.float64, False),
                                     ("slippage_compiled_f64", "slippage", torch.float64, True)):
        setup, solve, _ = time_ours(mug, compiled, mode, dtype, comp)
        runs[label] = {"s_per_variant": solve / n, "setup_s": setup, "iterations": ITERATIONS}
    libigl = {}
    for energy in ("spokes", "default"):
        for iterations in sorted({ITERATIONS, used}):
            setup, solve = time_libigl(mug, compiled, iterations, energy)
            libigl[f"{energy}_{iterations}"] = {"s_per_variant": solve / n, "setup_s": setup, "iterations": iterations}
    matched = libigl[f"spokes_{used}"]["s_per_variant"]
    libigl["spokes_converged"] = time_libigl_converged(mug, compiled[::LIBIGL_EVERY], tol, LIBIGL_CAP)
    print("libigl to convergence:", json.dumps(libigl["spokes_converged"]), flush=True)
    scaling = []
    tm = mug.to_trimesh()
    for options in ({"target_faces": 2_000}, {}, {"max_edge": 0.0095}):
        mesh = prepare(tm, remesh=None, **options)  # sizes as asked: no automatic remeshing or edge split
        c = radial_batch(mesh)
        _, t, _ = time_ours(mesh, c, "slippage", compile=True)
        scaling.append({"vertices": mesh.num_vertices, "s_per_variant": t / n})
    slope = float(np.polyfit(np.log([s["vertices"] for s in scaling]), np.log([s["s_per_variant"] for s in scaling]), 1)[0])
    spokes = libigl[f"spokes_{ITERATIONS}"]["s_per_variant"]
    return {"vertices": mug.num_vertices, "variants": n, "iterations": ITERATIONS, "default_iterations": used,
            "default_s_per_variant": runs["default"]["s_per_variant"],
            "default_compiled_s_per_variant": runs["default_compiled"]["s_per_variant"],
            "libigl_spokes_s_per_variant": matched,
            "speedup_default": libigl["spokes_converged"]["s_per_variant"] / runs["default"]["s_per_variant"],
            "speedup_default_is_lower_bound": libigl["spokes_converged"]["converged"] < libigl["spokes_converged"]["variants"],
            "speedup_default_compiled": libigl["spokes_converged"]["s_per_variant"] / runs["default_compiled"]["s_per_variant"],
            "speedup_default_same_iterations": matched / runs["default"]["s_per_variant"],
            "speedup_default_compiled_same_iterations": matched / runs["default_compiled"]["s_per_variant"],
            "speedup_default_vs_libigl_default_energy": libigl[f"default_{used}"]["s_per_variant"] / runs["default"]["s_per_variant"],
            "speedup_arap_mode": {k: spokes / runs[k]["s_per_variant"] for k in ("arap_eager_f64", "arap_compiled_f64", "arap_compiled_f32")},
            "runs": runs, "libigl": libigl, "scaling": scaling, "loglog_slope": slope}


def convergence(reference_iterations=400):
    """How far the default path ends from the converged shape: every built-in's preset solved with the
    default cap and tolerance and again with `reference_iterations` (tolerance 0), the distance as a
    fraction of the variant's largest move from rest; and the iterations the default took."""
    out = {}
    for name in BUILTINS:
        mesh = load_builtin(name)
        regions = detect_regions(mesh)
        groups = name_regions(mesh, regions, mesh.category)
        frame = object_frame(mesh, groups, regions)
        batches = {}
        for c in (compile_edits(mesh, regions, groups, frame, es) for es in preset(mesh.category, set(groups))):
            batches.setdefault(c.constraints.key(), []).append(c)
        errors, iterations, converged = [], [], 0
        for members in batches.values():
            solver = SlippageSolver(mesh.vertices, mesh.faces, members[0].constraints)
            targets = torch.stack([c.targets for c in members])
            reference = solver.solve(targets, iterations=reference_iterations, tol=0).vertices
            result = solver.solve(targets, iterations=DEFAULTS["iterations"].default, tol=DEFAULTS["tol"].default)
            move = (reference - mesh.vertices).norm(dim=-1).amax(dim=1).clamp_min(1e-12)
            errors += ((result.vertices - reference).norm(dim=-1).amax(dim=1) / move).tolist()
            iterations += result.iterations.tolist()
            converged += int(result.converged.sum())
        out[name] = {"variants": len(errors), "converged": converged, "error_median": float(np.median(errors)),
                     "error_max": max(errors), "iterations_mean": float(np.mean(iterations))}
        print(name, json.dumps(out[name]), flush=True)
    return out


def quality_table():
    cases = [(name, load_builtin(name), BUILTINS[name].category) for name in BUILTINS]
    for file, category in (("container_cup.stl", "container"), ("container_can.stl", "container"),
                           ("fastener_hex_nut.ply", "fastener"), ("gear_gearwheel.stl", "gear"),
                           ("bracket_anchor.off", "bracket"), ("bracket_joint.off", "bracket")):
        cases.append((file, prepare(SHARED / file, max_edge=0.05), category))
    # the CAD exports that prepare remeshes by default (remesh="auto"), as they come: their slivers fold
    for file, category in (("gear_gearwheel.stl", "gear"), ("bracket_anchor.off", "bracket"), ("bracket_joint.off", "bracket")):
        cases.append((f"{file} remesh off", prepare(SHARED / file, max_edge=0.05, remesh=None), category))
    rows = []
    for name, mesh, category in cases:
        row = quality_row(name, mesh, category)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def meets_targets(f) -> bool:
    """The targets a variant must meet: slippage and preserved attributes within 1 %, no inverted face,
    the edited regions within 1 % (unit frame) of the surface the edits ask for."""
    return (f["slippage_residual"] <= 0.01 and f["preserved_error"] <= 0.01 and f["inverted_faces"] == 0
            and f["edit_error"] <= 0.01)


def quality_row(name, mesh, category):
    """Figures over one object's preset for slipdiff (both handle modes) and the three baselines (on the
    default mode's handles)."""
    aug = augment(mesh, category=category, compile=True)
    compiled = compile_all(aug)
    sections = augment(mesh, category=category, compile=True, handles="sections")
    methods = {"slipdiff": [v.figures for v in aug.variants], "sections": [v.figures for v in sections.variants],
               "uniform": [], "axis": [], "arap": []}
    data = arap_precompute(mesh, compiled[0], 60)
    for c in compiled:
        methods["uniform"].append(quality(mesh, aug.regions, aug.groups, c, uniform_scaling(mesh, c, aug.frame)))
        methods["axis"].append(quality(mesh, aug.regions, aug.groups, c, axis_scaling(mesh, c, aug.frame)))
        d = arap_precompute(mesh, c, 60) if c.constraints.key() != compiled[0].constraints.key() else data
        methods["arap"].append(quality(mesh, aug.regions, aug.groups, c, torch.from_numpy(arap_solve(d, c.targets, mesh))))
    share = {mode: float(np.median([len(c.constraints.handles) / mesh.num_vertices for c in compile_all(a)]))
             for mode, a in (("dense", aug), ("sections", sections))}
    row = {"object": name, "variants": len(compiled), "converged": sum(v.converged for v in aug.variants),
           "variants_sections": len(sections.variants), "converged_sections": sum(v.converged for v in sections.variants),
           "handle_share_median": share}
    for method, figs in methods.items():
        row[method] = {"handle_error_max": max(f["handle_error"] for f in figs),
                       "slippage_residual_max": max(f["slippage_residual"] for f in figs),
                       "preserved_error_max": max(f["preserved_error"] for f in figs),
                       "variants_with_inverted_faces": sum(f["inverted_faces"] > 0 for f in figs),
                       "edit_error_max": max(f["edit_error"] for f in figs),
                       "variants_meeting_1pct": sum(meets_targets(f) for f in figs)}
    return row


if __name__ == "__main__":
    result = {}
    if "--quality" not in sys.argv:
        result = speed()
        print("speed:", json.dumps(result, indent=1), flush=True)
        result["convergence"] = convergence()
    if "--quick" not in sys.argv:
        result["quality"] = quality_table()
        result["modes"] = {mode: {"ok": sum(r[key]["variants_meeting_1pct"] for r in result["quality"]),
                                  "variants": sum(r[count] for r in result["quality"])}
                           for mode, key, count in (("dense", "slipdiff", "variants"), ("sections", "sections", "variants_sections"))}
        result["default_mode"] = inspect.signature(augment).parameters["handles"].default
    result["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))
