"""What augmentation buys: policies trained four ways, judged closed loop in MuJoCo on shapes they
never saw.

For each object (default: the mug and the spur gear) and each of --seeds training seeds, a
`slipdiff.policy.PointCloudPolicy` is trained for the same number of gradient steps on
  (a) source_only: the single source demonstration (`slipdiff demo --out`),
  (b) generated:   the validated dataset of `slipdiff generate` (24 variants of the preset),
  (c) on_the_fly:  `SlippageAugment` in the DataLoader (new shapes all the time, from the preset's
                   space widened by --reach),
  (d) pose_only:   the peers' way (MimicGen, DemoGen): the canonical shape at new start and goal
                   places on the table, the demo carried over object-relatively, as many validated
                   episodes as (b),
and judged by the main job's judge (slipdiff.sim.criteria) on held-out shapes: variants drawn from
the same widened space with a seed never used in training, and the real meshes of the object's category
in ../shared/meshes (prepared as the main job prepares them; they have no mapped contacts, so there
the judge does not check the pads against them). Apart from those, each policy is also judged on the
held-out variants on which the source demonstration itself, played unchanged, fails the judge (the
shapes that ask a policy to adapt; found among the held-out draws and --hard-draws more, at most
HARD_SHAPES an object, chosen before any policy is trained). Writes DIR/results.json, DIR/table.md,
DIR/plot.png and DIR/plot_hard.png.

Run: python training/experiment.py --out DIR [--quick] [--reach 1.5] [--hard-draws 40] [--eval-mesh PATH --eval-category C ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import roma
import torch

from slipdiff.atomic import write_json, write_text
from slipdiff.augmenter import CANONICAL, Augmenter
from slipdiff.cli import at_least
from slipdiff.correspondence import points_in_world, surface_samples
from slipdiff.demo import object_points, plan_pick_and_place, planned_object_path
from slipdiff.devices import resolve_device
from slipdiff.ik import solve_path
from slipdiff.lerobot_io import pose_to_vector, save_demo, write_episodes
from slipdiff.pipeline import Source, generate
from slipdiff.policy import (EpisodeWindows, PointCloudPolicy, load_policy, rollout_policy, save_policy,
                             train)
from slipdiff.realmeshes import real_sources
from slipdiff.robot import load_panda
from slipdiff.render import bar_chart
from slipdiff.sim.replay import actions_from_targets
from slipdiff.sim import convex_parts
from slipdiff.sim.validate import Job, demo_carries_over, run_job
from slipdiff.transforms import AugmentedWindows, SlippageAugment

SETS = ("source_only", "generated", "on_the_fly", "pose_only")
SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"
EVAL_SEED = 987_654  # held-out shapes: never a training seed
# Held-out shapes and (c)'s come from the preset's space half as wide again as the span of its 24
# points: within that span a policy trained on the source demo alone already carries over (it
# succeeded on all 30 held-out variants of the mug and of the nut at reach 1), so the experiment
# would not tell the training sets apart; (b) still trains on the 24 points themselves.
REACH = 1.5
HORIZON, BATCH = 10, 64
# The shapes the source demo does not carry over to: from the held-out draws and HARD_DRAWS more
# (seed EVAL_SEED + 1, also never a training seed), at most HARD_SHAPES an object. Within the
# preset's span there are few (the mug's 2 of 10 at reach 1.5), so the held-out rate alone says little
# about what a policy does where the demonstration does not already work.
HARD_DRAWS, HARD_SHAPES = 40, 8
# The mug and the gear: in 50 draws at reach 1.5 the source demo fails on 19 of the mug's shapes and 7
# of the gear's (widened 1.26 to 1.32 times), on none of the nut's (its bore edits leave the flats it
# is held by), so on the nut every training set does as well as the demo itself.
DEFAULT_OBJECTS = ["mug", "spur_gear"]


def relocations(generator: torch.Generator, count: int, start: torch.Tensor, goal: torch.Tensor,
                shift: float = 0.05, turn: float = 0.5) -> torch.Tensor:
    """(count, 2, 4, 4) world motions that put the start and the goal elsewhere on the table: up to
    `shift` m in x and y and `turn` rad about the vertical through the object's place."""
    out = torch.eye(4, dtype=torch.float64).repeat(count, 2, 1, 1)
    for k, place in enumerate((start, goal)):
        u = torch.rand(count, 3, generator=generator, dtype=torch.float64) * 2 - 1
        R = roma.rotvec_to_rotmat(torch.stack([torch.zeros(count), torch.zeros(count), u[:, 2] * turn], -1).double())
        p = place[:3, 3]
        out[:, k, :3, :3] = R
        out[:, k, :3, 3] = p + torch.cat([u[:, :2] * shift, torch.zeros(count, 1)], 1) - (R @ p[:, None])[..., 0]
    return out


def pose_only_dataset(aug: Augmenter, count: int, root: Path, seed: int) -> int:
    """`count` validated episodes of the canonical shape at new places (or fewer, when 4 x count
    draws do not give them), written as a LeRobot dataset at root; returns how many. The demo is
    carried over object-relatively, as MimicGen does: the same grasp in the object's frame and the
    same timeline, planned from where the robot stands to the new start and on to the new goal."""
    g = torch.Generator().manual_seed(seed)
    demo, panda = aug.demo, load_panda()
    home = panda.fk(panda.home).numpy()
    samples = surface_samples(aug.mesh, 256)
    canonical, faces = object_points(aug.mesh), aug.mesh.faces.numpy()
    parts = convex_parts(canonical, faces)
    episodes = []
    for _ in range(4 * count):
        if len(episodes) == count:
            break
        move = relocations(g, 1, torch.as_tensor(demo.start_pose), torch.as_tensor(demo.goal_pose))[0].numpy()
        start, goal = move[0] @ demo.start_pose, move[1] @ demo.goal_pose
        plan = plan_pick_and_place(start, goal, demo.grasp, demo.width, home, demo.fps)
        path = solve_path(panda, torch.as_tensor(plan.tcp)[None])
        if not bool(path.ok[0]):
            continue
        q = path.q[0].numpy()
        job = Job(demo.fps, plan.phase, plan.phases, parts, start, goal, demo.contact_points, q, plan.fingers,
                  demo.centre, planned_object_path(plan, start, goal, demo.grasp))
        verdict, rollout = run_job(job)
        if verdict.success:
            episodes.append({"state": rollout.qpos, "action": actions_from_targets(q, plan.fingers),
                             "object_pose": pose_to_vector(rollout.object_poses),
                             "object_points": points_in_world(canonical, faces, samples, rollout.object_poses),
                             "images": {}, "edit_set": json.dumps({"name": "pose only", "edits": []}), "success": True,
                             "task": "pick and place", "object": aug.mesh.name, "variant": len(episodes),
                             "cause": None, "grasp": "kept", "figures": verdict.figures})
    if episodes:
        write_episodes(root, episodes, fps=demo.fps, image_size=0, repo_id="slipdiff/pose_only")
    return len(episodes)


def training_data(name: str, out: Path, variants: int, workers: int, reach: float) -> dict:
    """The datasets of (a), (b) and (d) for one object, made once (kept in OUT/data), and the
    augmenter of (c) and of the held-out shapes, drawing from the preset's space widened by `reach`."""
    aug = Augmenter(name, reach=reach)
    data = out / "data" / name
    source = data / "source"
    if not source.exists():
        save_demo(aug.demo, source, mesh=aug.mesh)
    summary = generate([Source(name)], data / "generated", variants=variants, workers=max(1, workers), image_size=0,
                       progress=False)
    count = summary["episodes"]
    pose = data / "pose_only"
    made = pose_only_dataset(aug, count, pose, seed=7) if not pose.exists() else count
    return {"augmenter": aug, "source_only": source, "generated": data / "generated" / "dataset", "pose_only": pose,
            "episodes": {"generated": count, "pose_only": made}}


def loader(kind: str, data: dict, seed: int, workers: int):
    if kind == "on_the_fly":
        windows = AugmentedWindows(SlippageAugment(data["augmenter"], seed=seed + 1000), HORIZON, pool=16, refresh=512)
        return torch.utils.data.DataLoader(windows, batch_size=BATCH, num_workers=workers, persistent_workers=workers > 0)
    windows = EpisodeWindows(data[kind], HORIZON)
    return torch.utils.data.DataLoader(windows, batch_size=BATCH, shuffle=True, drop_last=len(windows) >= BATCH,
                                       generator=torch.Generator().manual_seed(seed))


def evaluation_jobs(aug: Augmenter, count: int, extra: list, hard_draws: int) -> list[dict]:
    """Every shape a policy is judged on, as {"shape", "job", "points" (object frame), "start" (robot),
    "held_out", "hard"}: `count` variants drawn with EVAL_SEED and each real mesh of the category (its
    own job, no mapped contacts) are the held-out shapes; "hard" marks the held-out variants, and those
    of `hard_draws` more, on which the source demo played unchanged fails (at most HARD_SHAPES)."""
    params = aug.get_params(torch.Generator().manual_seed(EVAL_SEED), count)
    params += aug.get_params(torch.Generator().manual_seed(EVAL_SEED + 1), hard_draws)
    out, hard = [], 0
    for k, item in enumerate(aug.jobs(params)):
        if item is None:  # a shape whose transferred demo fails before simulation is no test of a policy
            continue
        fails = hard < HARD_SHAPES and not demo_carries_over(aug.demo, item[0])
        hard += fails
        if k < count or fails:
            out.append({"shape": f"{aug.mesh.name} held-out {k}" + (" (demo fails)" if fails else ""), "job": item[0],
                        "points": item[1], "start": aug.demo.joints[0], "held_out": k < count, "hard": fails})
    for source in extra:
        real = Augmenter(source.path, source.category, size=source.size)
        job, points = real.jobs([{"family": CANONICAL}])[0]
        job.contacts = None
        out.append({"shape": source.name, "job": job, "points": points, "start": aug.demo.joints[0],
                    "held_out": True, "hard": False})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="tiny step counts: that the pieces fit, not the result")
    p.add_argument("--objects", nargs="+", help="built-in objects (default: mug and spur_gear; --quick: hex_nut)")
    p.add_argument("--seeds", type=at_least(1), help="training seeds per set (default 3; --quick 1)")
    p.add_argument("--steps", type=at_least(1), help="gradient steps per policy (default 1500; --quick 20)")
    p.add_argument("--held-out", type=at_least(1), help="held-out variants per object (default 10; --quick 1)")
    p.add_argument("--reach", type=float, default=REACH,
                   help=f"the space (c) trains on and the held-out shapes come from: the span of the preset's 24 "
                        f"points widened this many times about its centre (default {REACH:g}; 1: the span)")
    p.add_argument("--hard-draws", type=at_least(0),
                   help=f"held-out draws beyond --held-out in which to look for shapes the source demo fails on "
                        f"(default {HARD_DRAWS}; --quick 2)")
    p.add_argument("--eval-mesh", action="append", default=[], help="another held-out real mesh (repeatable)")
    p.add_argument("--eval-category", action="append", default=[], help="its category (one per --eval-mesh)")
    p.add_argument("--evaluate-only", action="store_true",
                   help="judge the policies already in DIR/policies again (after a change to the judge), no training")
    p.add_argument("--workers", type=at_least(0), default=2)
    p.add_argument("--device", default="auto")
    args = p.parse_args(argv)
    if len(args.eval_mesh) != len(args.eval_category):
        print("experiment: error: give one --eval-category per --eval-mesh", file=sys.stderr)
        return 2
    quick = args.quick
    objects = args.objects or (["hex_nut"] if quick else DEFAULT_OBJECTS)
    seeds = args.seeds or (1 if quick else 3)
    steps = args.steps or (20 if quick else 1500)
    held_out = args.held_out or (1 if quick else 10)
    hard_draws = args.hard_draws if args.hard_draws is not None else (2 if quick else HARD_DRAWS)
    device = resolve_device(args.device)
    out = Path(args.out)
    started = time.perf_counter()
    extra = [Source(Path(m).stem, m, c) for m, c in zip(args.eval_mesh, args.eval_category)]
    rows, per_mesh, found = [], {}, {}
    for name in objects:
        data = None if args.evaluate_only else training_data(name, out, 2 if quick else 24, args.workers, args.reach)
        aug = Augmenter(name, reach=args.reach) if data is None else data["augmenter"]
        reals = [s for s in real_sources(SHARED, fetched=False) if s.category == aug.category][: 1 if quick else None]
        shapes = evaluation_jobs(aug, held_out, reals + [s for s in extra if s.category == aug.category], hard_draws)
        hard = sum(s["hard"] for s in shapes)
        found[name] = {"hard": hard, "draws": held_out + hard_draws}
        made = f"{data['episodes']} episodes for (b) and (d)" if data else "the policies trained before"
        print(f"{name}: {made}; {sum(s['held_out'] for s in shapes)} held-out shapes, {hard} of them or of "
              f"{hard_draws} more draws where the source demo fails", flush=True)
        for kind in SETS:
            for seed in range(seeds):
                folder = out / "policies" / f"{name}-{kind}-{seed}"
                t = time.perf_counter()
                if args.evaluate_only:
                    policy, losses = load_policy(folder), json.loads((folder / "losses.json").read_text())
                else:
                    torch.manual_seed(seed)
                    policy = PointCloudPolicy(HORIZON)
                    losses = train(policy, loader(kind, data, seed, args.workers), steps, device=device, progress=not quick)
                    policy.cpu()
                    save_policy(policy, folder, {"object": name, "set": kind, "seed": seed, "steps": steps}, losses)
                for s in shapes:
                    _, verdict = rollout_policy(policy, s["job"], s["points"], s["start"])
                    rows.append({"object": name, "set": kind, "seed": seed, "shape": s["shape"], "success": verdict.success,
                                 "cause": verdict.cause, "held_out": s["held_out"], "hard": s["hard"]})
                    per_mesh.setdefault(s["shape"], {}).setdefault(kind, []).append(verdict.success)
                mine = [r for r in rows if r["object"] == name and r["set"] == kind and r["seed"] == seed]
                done = [r["success"] for r in mine if r["held_out"]]
                tough = [r["success"] for r in mine if r["hard"]]
                print(f"  {kind:<11} seed {seed}: {sum(done)}/{len(done)} held-out shapes, {sum(tough)}/{len(tough)} where "
                      f"the source demo fails, train {time.perf_counter() - t:.0f} s, loss {np.mean(losses[-20:]):.4f}", flush=True)
    results = summarise(rows, per_mesh, seeds)
    results.update(objects=objects, steps=steps, reach=args.reach, minutes=round((time.perf_counter() - started) / 60, 1), quick=quick,
                   evaluate_only=args.evaluate_only, hard_shapes=found)
    write_json(out / "results.json", results)
    write_json(out / "rollouts.json", rows)
    write_text(out / "table.md", table(results))
    bar_chart({k: results["held_out"][k] for k in SETS}, {k: results["spread"][k] for k in SETS}, out / "plot.png",
              title=f"success on held-out shapes ({', '.join(objects)}; {seeds} seeds)")
    if None not in results["hard"].values():
        bar_chart(results["hard"], results["hard_spread"], out / "plot_hard.png",
                  title=f"where the source demo fails ({', '.join(objects)}; {seeds} seeds)")
    print(table(results))
    return 0


def summarise(rows: list[dict], per_mesh: dict, seeds: int) -> dict:
    """Success per training set, mean over seeds (and objects) and its spread: on the held-out shapes
    ("held_out", "spread") and on those where the source demo fails ("hard", "hard_spread"; None
    where there are none)."""
    out = {"seeds": seeds,
           "per_mesh": {m: {k: round(float(np.mean(v)), 4) for k, v in sets.items()} for m, sets in per_mesh.items()}}
    for key, spread in (("held_out", "spread"), ("hard", "hard_spread")):
        out[key], out[spread] = {}, {}
        for kind in SETS:
            by_seed = [np.mean(hits) for s in range(seeds)
                       if (hits := [r["success"] for r in rows if r["set"] == kind and r["seed"] == s and r[key]])]
            out[key][kind] = round(float(np.mean(by_seed)), 4) if by_seed else None
            out[spread][kind] = round(float(np.std(by_seed)), 4) if by_seed else None
    return out


def table(results: dict) -> str:
    def rate(value):
        return "-" if value is None else f"{100 * value:.1f} %"

    def spread(value):
        return "-" if value is None else f"{100 * value:.1f}"

    hard = sum(f["hard"] for f in results.get("hard_shapes", {}).values())
    lines = [f"| training set | success on held-out shapes (mean over seeds) | spread (std) | where the source demo fails "
             f"({hard} shapes) | spread (std) |", "|---|---|---|---|---|"]
    lines += [f"| {k} | {rate(results['held_out'][k])} | {spread(results['spread'][k])} | {rate(results['hard'][k])} | "
              f"{spread(results['hard_spread'][k])} |" for k in SETS]
    lines += ["", "| shape | " + " | ".join(SETS) + " |", "|---|" + "---|" * len(SETS)]
    lines += [f"| {m} | " + " | ".join(f"{100 * v.get(k, math.nan):.0f} %" for k in SETS) + " |"
              for m, v in results["per_mesh"].items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
