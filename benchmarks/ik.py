"""Batched IK against pytorch-kinematics' PseudoInverseIK on the same 1000 reachable targets.

Targets are the TCP poses of seeded random in-limit joint configurations (float64, CPU). The baseline
runs with the issue's settings (10 retries, 50 iterations, joint limits, 1 mm / 0.01 rad), once as it
comes and once with `early_stopping_any_converged=True`, its fastest setting. Each solver runs
`--repeats` times; the best time counts. Last line: one JSON object. Run: python benchmarks/ik.py
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from slipdiff import se3
from slipdiff.ik import POSITION_TOL, ROTATION_TOL, solve_ik
from slipdiff.robot import load_panda


def best_time(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def converged_share(panda, q, targets):
    e = se3.pose_error(panda.fk(q), targets)
    ok = (e[:, :3].norm(dim=-1) <= POSITION_TOL) & (e[:, 3:].norm(dim=-1) <= ROTATION_TOL)
    return ok.double().mean().item()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    import pytorch_kinematics as pk

    panda = load_panda()
    targets = panda.fk(panda.random_configurations(args.targets, torch.Generator().manual_seed(0)))
    ours_s, result = best_time(lambda: solve_ik(panda, targets, generator=torch.Generator().manual_seed(1)),
                               args.repeats)
    limits = torch.stack([panda.lower, panda.upper], 1)
    baselines = {}
    for name, extra in (("default", {}), ("early_stopping", {"early_stopping_any_converged": True})):
        ik = pk.PseudoInverseIK(panda.chain, max_iterations=50, num_retries=10, joint_limits=limits,
                                pos_tolerance=POSITION_TOL, rot_tolerance=ROTATION_TOL, **extra)
        seconds, sol = best_time(lambda: ik.solve(pk.Transform3d(matrix=targets, dtype=targets.dtype)), args.repeats)
        # The best of its retries per target, checked with the same error measure as ours.
        q = sol.solutions[torch.arange(args.targets), _best(sol)]
        baselines[name] = {"seconds": round(seconds, 4), "converged": converged_share(panda, q, targets),
                           "converged_reported": sol.converged_any.double().mean().item()}
    base = baselines["default"]
    out = {
        "targets": args.targets,
        "ours_s": round(ours_s, 4),
        "baseline_s": base["seconds"],
        "speedup": round(base["seconds"] / ours_s, 1),
        "converged": converged_share(panda, result.q, targets),
        "baseline_converged": base["converged"],
        "within_limits": panda.within_limits(result.q).double().mean().item(),
        "speedup_vs_early_stopping": round(baselines["early_stopping"]["seconds"] / ours_s, 1),
        "baselines": baselines,
        "evaluations_per_target": round(result.evaluations / args.targets, 1),
    }
    print(json.dumps(out))


def _best(sol):
    cost = sol.err_pos / POSITION_TOL + sol.err_rot / ROTATION_TOL
    return cost.argmin(1)


if __name__ == "__main__":
    main()
