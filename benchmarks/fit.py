"""Cylinder fit (Eq. 1, Newton) and region detection timings. Last line: one JSON object.

Cylinder fits run on noisy synthetic cylinder patches (1 % noise, full and 90-degree arcs) of 1k,
10k and 100k points, 5 seeds each; region detection runs on the built-in mug refined to about
1k, 10k and 100k vertices. Run: python benchmarks/fit.py
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import torch

from slipdiff import detect_regions, fit_cylinder, load_builtin, prepare


def cylinder_patch(n, arc, seed):
    gen = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, dtype=torch.float64, generator=gen) * arc
    z = torch.rand(n, dtype=torch.float64, generator=gen) - 0.5
    pts = torch.stack([0.3 * theta.cos(), 0.3 * theta.sin(), z], 1)
    nrm = torch.stack([theta.cos(), theta.sin(), torch.zeros_like(z)], 1)
    pts = pts + 0.003 * torch.randn(pts.shape, dtype=torch.float64, generator=gen)
    rot, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=gen))
    return pts @ rot.T, nrm @ rot.T


def bench_fit():
    fit_cylinder(*cylinder_patch(500, math.pi, 0))  # warm-up
    out = {}
    for n in (1_000, 10_000, 100_000):
        iters, times, errors = [], [], []
        for seed in range(5):
            for arc in (2 * math.pi, math.pi / 2):
                pts, nrm = cylinder_patch(n, arc, seed)
                t = time.perf_counter()
                fit = fit_cylinder(pts, nrm)
                times.append(time.perf_counter() - t)
                iters.append(fit.iterations)
                errors.append(abs(fit.radius / 0.3 - 1))
        out[str(n)] = {"iterations_mean": float(np.mean(iters)), "iterations_max": int(max(iters)),
                       "seconds_mean": float(np.mean(times)), "radius_rel_error_max": float(max(errors))}
    return out


def bench_regions():
    mug = load_builtin("mug").to_trimesh()
    out = []
    for options in ({"target_faces": 2_000}, {}, {"max_edge": 0.0095}):  # about 1k, 10k, 100k vertices
        mesh = prepare(mug, remesh=None, **options)  # sizes as asked: no automatic remeshing or edge split
        t = time.perf_counter()
        regions = detect_regions(mesh)
        out.append({"vertices": mesh.num_vertices, "seconds": time.perf_counter() - t, "regions": len(regions)})
    v = np.log([r["vertices"] for r in out])
    s = np.log([r["seconds"] for r in out])
    return out, float(np.polyfit(v, s, 1)[0])


if __name__ == "__main__":
    fits = bench_fit()
    print("cylinder fit:", json.dumps(fits, indent=1))
    regions, slope = bench_regions()
    print("region detection:", json.dumps(regions, indent=1))
    print(json.dumps({"cylinder_fit": fits, "region_detection": regions, "region_detection_loglog_slope": slope}))
