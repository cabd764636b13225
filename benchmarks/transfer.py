"""Trajectory transfer of a 300-step source demo to 24 variants: Stage 1, Stage 2, checks, IK.

For each built-in object: its scripted demo (recorded first, not timed) and its preset's 24 variants
(deformed first, not timed), then transfer + pre-simulation checks + joint paths, best of `--repeats`.
Also counts how many variants reach the simulator (no IK or collision failure). CPU, float64.
Last line: one JSON object. Run: python benchmarks/transfer.py [--objects mug ...]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from slipdiff import builtin_names, load_builtin
from slipdiff.augment import augment
from slipdiff.demo import record_demo
from slipdiff.robot import load_panda
from slipdiff.transfer import check_collisions, solve_joints, transfer


def run_once(demo, mesh, vertices, rotations, panda):
    t0 = time.perf_counter()
    out = transfer(demo, mesh, vertices, rotations)
    t1 = time.perf_counter()
    out.collision = check_collisions(demo, mesh, vertices, out)
    t2 = time.perf_counter()
    solve_joints(demo, out, panda)
    t3 = time.perf_counter()
    split = {k: v for k, v in out.seconds.items()}
    split.update(collision_checks=t2 - t1, ik=t3 - t2)
    return t3 - t0, split, out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", nargs="*", default=builtin_names())
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    panda = load_panda()
    per_object = {}
    for name in args.objects:
        mesh = load_builtin(name)
        demo = record_demo(mesh)
        aug = augment(mesh, category=mesh.category, score=False)
        vertices = torch.stack([v.vertices for v in aug.variants])
        rotations = torch.stack([v.rotations for v in aug.variants])
        best = None
        for _ in range(args.repeats):
            seconds, split, out = run_once(demo, mesh, vertices, rotations, panda)
            if best is None or seconds < best[0]:
                best = (seconds, split, out)
        seconds, split, out = best
        causes = out.causes()
        per_object[name] = {
            "steps": demo.steps, "variants": len(aug.variants), "seconds_per_24_variants": round(seconds * 24 / len(aug.variants), 3),
            "split": {k: round(v, 4) for k, v in split.items()},
            "to_simulation": sum(c is None for c in causes), "ik_failures": causes.count("ik"),
            "collision_failures": causes.count("collision"), "curvature_changes": int(out.curvature_change.sum()),
            "grasps_replaced": int(out.replaced.sum()),
            "ik_steps_converged": round(out.joints.converged.double().mean().item(), 5),
        }
        print(name, json.dumps(per_object[name]))
    times = [o["seconds_per_24_variants"] for o in per_object.values()]
    stages = {k: round(sum(o["split"][k] for o in per_object.values()) / len(per_object), 4)
              for k in next(iter(per_object.values()))["split"]}
    print(json.dumps({"steps": 300, "variants": 24, "seconds_per_24_variants": round(sum(times) / len(times), 3),
                      "worst_seconds_per_24_variants": max(times), "seconds_by_stage": stages, "objects": per_object}))


if __name__ == "__main__":
    main()
