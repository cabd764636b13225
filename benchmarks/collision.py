"""Collision models of variants: coacd on every variant against the canonical parts carried through Phi.

For each built-in object and `--variants` of its preset: the time to make the variant's collision
parts both ways (carried: per variant, after the parts are embedded on the canonical surface once per
object, `embed_seconds`), and their fidelity against the variant's own surface: how far the parts' hulls
reach outside it (`excess_mm`, the 99th percentile of hull surface samples outside the mesh) and how
much of its surface they leave uncovered (`uncovered`, share of surface samples more than 1 mm outside
every hull). Last line: one JSON object. Run: python benchmarks/collision.py [--variants 4]
"""

from __future__ import annotations

import argparse
import json
import time

import igl
import numpy as np
import trimesh

from slipdiff import builtin_names, load_builtin
from slipdiff.augment import augment
from slipdiff.demo import object_points
from slipdiff.sim.collision import convex_parts, embed_parts


def fidelity(parts, points: np.ndarray, faces: np.ndarray, samples: int = 3000) -> dict:
    surface = trimesh.Trimesh(points, faces, process=False)
    outside = []
    for v, _ in parts:
        hull = trimesh.convex.convex_hull(v)
        pts = hull.sample(400, seed=0) if hasattr(hull, "sample") else hull.vertices
        inside = igl.fast_winding_number(points, faces, pts) > 0.5
        d, _, _ = igl.point_mesh_squared_distance(pts, points, faces)
        outside.append(np.sqrt(d[~inside]))
    outside = np.concatenate(outside) if outside else np.zeros(1)
    probe = trimesh.sample.sample_surface(surface, samples, seed=1)[0]
    uncovered = np.ones(len(probe), dtype=bool)
    for v, _ in parts:
        hull = trimesh.convex.convex_hull(v)
        # signed distance to the hull: negative inside; covered when within 1 mm
        uncovered &= -trimesh.proximity.signed_distance(hull, probe) > 1e-3
    return {"excess_mm": float(np.percentile(outside, 99) * 1000) if outside.size else 0.0,
            "uncovered": float(uncovered.mean())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=4)
    parser.add_argument("--objects", nargs="*", default=builtin_names())
    args = parser.parse_args()
    rows = {}
    for name in args.objects:
        mesh = load_builtin(name)
        canonical, faces = object_points(mesh), mesh.faces.numpy()
        own_parts = convex_parts(canonical, faces)  # cached: the set-up paid for it
        t = time.perf_counter()
        parts = embed_parts(own_parts, canonical, faces)  # once per object
        t_embed = time.perf_counter() - t
        aug = augment(mesh, category=mesh.category, variants=args.variants, seed=3, score=False)
        rows[name] = {"coacd": [], "carried": []}
        for v in aug.variants:
            points = object_points(mesh, v.vertices)
            t = time.perf_counter()
            own = convex_parts(points, faces, cache=False)
            t_own = time.perf_counter() - t
            t = time.perf_counter()
            moved = parts.carry(points)
            t_carry = time.perf_counter() - t
            rows[name]["coacd"].append({"seconds": t_own, **fidelity(own, points, faces)})
            rows[name]["carried"].append({"seconds": t_carry, **fidelity(moved, points, faces)})
        summary = {m: {k: round(float(np.mean([r[k] for r in rows[name][m]])), 4) for k in ("seconds", "excess_mm", "uncovered")}
                   for m in ("coacd", "carried")}
        rows[name] = {**summary, "embed_seconds": round(t_embed, 4)}
        print(name, json.dumps(summary), flush=True)
    mean = {m: {k: round(float(np.mean([r[m][k] for r in rows.values()])), 4) for k in ("seconds", "excess_mm", "uncovered")}
            for m in ("coacd", "carried")}
    mean["embed_seconds"] = round(float(np.mean([r["embed_seconds"] for r in rows.values()])), 4)
    print(json.dumps({"variants_per_object": args.variants, "mean": mean, "objects": rows}))


if __name__ == "__main__":
    main()
