"""The torch paths on a GPU: gradcheck on the device, the same answers as the CPU, and timings.

1. gradcheck (float64, on the device) of the deformation solver (an icosphere with a sphere and a rigid
   region, plain and accelerated iterations) and of the IK (the implicit gradient at a solution);
2. the mug's preset variants (24, one batch per handle set) and the nut demo's IK paths solved on the
   CPU and on the device: largest vertex and joint differences;
3. per-variant deformation and IK seconds, CPU against the device (the best of --repeats, after one
   warm-up run that also builds the factorisations).

Run on a GPU machine: python benchmarks/gpu_check.py (a few minutes). --device cpu runs the same on
the CPU against itself (to check the script on a machine without a GPU). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch
import trimesh

from slipdiff import load_builtin, se3
from slipdiff.augment import augment, compile_all, solve_edit_sets
from slipdiff.deform import Constraints, SlippageSolver, SlipRegion
from slipdiff.demo import cached_demo
from slipdiff.devices import resolve_device
from slipdiff.errors import SlipdiffError
from slipdiff.ik import solve_ik
from slipdiff.robot import load_panda
from slipdiff.transfer import solve_joints, transfer


def solver_gradcheck(device: torch.device) -> dict:
    """gradcheck of the solver's output with respect to the handle targets, on `device`."""
    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    rest = torch.tensor(ball.vertices, dtype=torch.float64)
    handles = torch.tensor([0, 3, 7, 11, 20])
    top = torch.nonzero(rest[:, 2] > 0.2).squeeze(1)
    constraints = Constraints(handles, [SlipRegion("sphere", torch.arange(len(rest))), SlipRegion("rigid", top)])
    solver = SlippageSolver(rest, torch.tensor(ball.faces), constraints, device=device)
    gen = torch.Generator().manual_seed(0)
    base = (rest[handles] + 0.05 * torch.randn(len(handles), 3, dtype=torch.float64, generator=gen)).to(device)
    weights = torch.randn(len(rest), 3, dtype=torch.float64, generator=gen).to(device)
    out = {}
    for accelerate in (False, True):
        def f(t):  # the implicit gradient of the converged shape
            return (solver.solve(t, iterations=1000, tol=0, accelerate=accelerate).vertices[0] * weights).sum()
        out["accelerated" if accelerate else "plain"] = bool(
            torch.autograd.gradcheck(f, (base.clone().requires_grad_(),), eps=1e-6, atol=1e-5, fast_mode=True))
    return out


def ik_gradcheck(device: torch.device) -> bool:
    panda = load_panda(device=device)
    q_star = panda.home.clone()[None]
    T0 = panda.fk(q_star)

    def solve(xi):
        return solve_ik(panda, T0 @ se3.exp(xi), q0=q_star, iterations=60, restarts=0, pos_tol=1e-12, rot_tol=1e-12).q

    xi = torch.zeros(1, 6, dtype=torch.float64, device=device, requires_grad=True)
    return bool(torch.autograd.gradcheck(solve, (xi,), eps=1e-6, atol=1e-5))


def best(fn, repeats: int, device: torch.device):
    """(best seconds, last result) of `repeats` runs after one warm-up."""
    out = fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t = time.perf_counter()
        out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t)
    return min(times), out


def compare(device: torch.device, repeats: int) -> dict:
    """The mug's variants and the nut's IK paths on the CPU and on `device`: differences and timings."""
    cpu = torch.device("cpu")
    mug = load_builtin("mug")
    aug = augment(mug, score=False)  # the preset's edit sets, regions and frame
    compiled = compile_all(aug)
    edit_sets = [c.edit_set for c in compiled]
    figures = {}
    results = {}
    for name, d in (("cpu", cpu), ("device", device)):
        solvers: dict = {}
        seconds, variants = best(lambda d=d, s=solvers: solve_edit_sets(mug, aug.regions, aug.groups, aug.frame, edit_sets,
                                                                         score=False, solvers=s, device=d), repeats, d)
        results[name] = variants
        figures[f"deform_s_per_variant_{name}"] = seconds / len(edit_sets)
    figures["deform_max_vertex_difference"] = max(float((a.vertices - b.vertices).abs().max())
                                                  for a, b in zip(results["cpu"], results["device"]))
    figures["deform_same_iterations"] = all(a.iterations == b.iterations for a, b in zip(results["cpu"], results["device"]))
    nut = load_builtin("hex_nut")
    demo = cached_demo(nut)
    nut_aug = augment(nut, score=False)
    V = torch.stack([v.vertices for v in nut_aug.variants])
    R = torch.stack([v.rotations for v in nut_aug.variants])
    moved = transfer(demo, nut, V, R)
    paths = {}
    for name, d in (("cpu", cpu), ("device", device)):
        panda = load_panda(device=d)
        seconds, paths[name] = best(lambda p=panda: solve_joints(demo, moved, p), repeats, d)
        figures[f"ik_s_per_variant_{name}"] = seconds / len(V)
    figures["ik_max_joint_difference_rad"] = float((paths["cpu"].q - paths["device"].q).abs().max())
    figures["ik_same_verdicts"] = bool(torch.equal(paths["cpu"].ok, paths["device"].ok))
    figures["deform_speedup"] = figures["deform_s_per_variant_cpu"] / figures["deform_s_per_variant_device"]
    figures["ik_speedup"] = figures["ik_s_per_variant_cpu"] / figures["ik_s_per_variant_device"]
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="the device to check against the CPU (default cuda)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    try:
        device = resolve_device(args.device)
    except SlipdiffError as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"checking {device} ({card}) against the CPU", file=sys.stderr)
    report = {"device": str(device), "card": card, "torch": torch.__version__,
              "solver_gradcheck": solver_gradcheck(device), "ik_gradcheck": ik_gradcheck(device), **compare(device, args.repeats)}
    report["ok"] = bool(all(report["solver_gradcheck"].values()) and report["ik_gradcheck"]
                        and report["deform_max_vertex_difference"] < 1e-6 and report["ik_max_joint_difference_rad"] < 1e-4
                        and report["ik_same_verdicts"])
    print(json.dumps(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
