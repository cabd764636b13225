"""The main job end to end: success per category, the ablations of the transfer and the judge, and
validated episodes per hour on this machine.

One run of `slipdiff.pipeline.generate` on the built-in objects with the paper's protocol (24 variants
each) in a fresh folder, everything included (demos from the cache, deformation, IK, collision checks,
simulation, both cameras, the dataset written with video cameras); with --real also on the real meshes of ../shared/meshes
and of the fetched collection (`slipdiff.realmeshes`, units inferred, categories from the
catalogue). Then the same folder again with --images png and then video: nothing is simulated again, the dataset
is written once in each form (the write stage's seconds and the dataset's size, video beside PNG). Then, in the same run
and without cameras or dataset, the same objects again:
- with the paper's literal Stage 2 (the hand keeps its pose relative to the object), and
- with each finger friction of --sweep (the judge's friction cones follow the friction that runs).
Per category: strict success (mapped contacts only: a replaced grasp counts as a failure), success
with replaced grasps, the paper's Stage 2, and the friction sweep.
Last line: one JSON object.
With --backend ray the main run is made a second time on a local Ray cluster of --workers CPUs, and
both episodes-per-hour figures are printed. With --one-camera NAME it is made once more (locally) with
only that camera (`--cameras NAME`), for its episodes per hour beside the default's.
Run: python benchmarks/pipeline.py [--workers 2] [--variants 24] [--real] [--sweep 0.5,0.7,1.0] [--backend ray]
     [--one-camera front]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from slipdiff import builtin_names
from slipdiff.pipeline import Source, generate
from slipdiff.realmeshes import real_sources
from slipdiff.report import PAPER_TABLE_I
from slipdiff.sim.scene import CAMERAS

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def _rates(summary: dict, key: str) -> dict:
    return {c: round(100 * r, 1) for c, r in summary[key].items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variants", type=int, default=24)
    parser.add_argument("--real", action="store_true", help="also the real meshes (../shared/meshes and the fetched ones)")
    parser.add_argument("--sweep", default="0.5,0.7,1.0", help="finger frictions to run (default 0.5,0.7,1.0)")
    parser.add_argument("--backend", choices=["local", "ray"], default="local",
                        help="ray: the main run again on a local Ray cluster of --workers CPUs, episodes per hour of both")
    parser.add_argument("--one-camera", choices=CAMERAS, help="also the main run with only this camera")
    parser.add_argument("--out", help="keep the runs here (default: a temporary folder)")
    args = parser.parse_args()
    sources = [Source(n) for n in builtin_names()]
    if args.real:
        sources += real_sources(SHARED)
    root = Path(args.out or tempfile.mkdtemp(prefix="slipdiff-bench-"))
    t = time.perf_counter()
    summary = generate(sources, root / "run", variants=args.variants, workers=args.workers)
    wall = time.perf_counter() - t
    for name, o in summary["objects"].items():
        print(name, json.dumps(o))
    backends = {"local": round(summary["episodes"] / wall * 3600, 1)}
    if args.backend == "ray":
        t = time.perf_counter()
        on_ray = generate(sources, root / "ray", variants=args.variants, workers=args.workers, backend="ray", progress=False)
        backends["ray"] = round(on_ray["episodes"] / (time.perf_counter() - t) * 3600, 1)
        print("backends", json.dumps(backends))
    one_camera = None
    if args.one_camera:
        t = time.perf_counter()
        alone = generate(sources, root / args.one_camera, variants=args.variants, workers=args.workers,
                         cameras=[args.one_camera], progress=False)
        one_camera = {"camera": args.one_camera, "episodes": alone["episodes"],
                      "episodes_per_hour": round(alone["episodes"] / (time.perf_counter() - t) * 3600, 1)}
        print("one_camera", json.dumps(one_camera))
    # the main run writes its dataset beside the rollouts; these reruns simulate nothing and write it once each
    rebuilt = {kind: generate(sources, root / "run", variants=args.variants, workers=args.workers, images=kind,
                              progress=False) for kind in ("png", "video")}
    images = {kind: {"write_seconds": round(s["seconds_by_stage"]["write"], 1),
                     "dataset_mb": round(s["dataset"]["bytes"] / 1e6, 1) if s["dataset"] else None}
              for kind, s in rebuilt.items()}
    print("images", json.dumps(images))
    paper = generate(sources, root / "paper_stage2", variants=args.variants, workers=args.workers, stage2="paper",
                     image_size=0, progress=False)
    print("paper_stage2", json.dumps({n: o.get("success_rate") for n, o in paper["objects"].items()}))
    sweep = {}
    for friction in (float(f) for f in args.sweep.split(",")):
        if friction == 1.0:
            sweep[f"{friction:g}"] = _rates(summary, "categories")
            continue
        run = generate(sources, root / f"friction_{friction:g}", variants=args.variants, workers=args.workers,
                       friction=friction, image_size=0, progress=False)
        print(f"friction {friction:g}", json.dumps({n: o.get("success_rate") for n, o in run["objects"].items()}))
        sweep[f"{friction:g}"] = _rates(run, "categories")
    print(json.dumps({
        "episodes": summary["episodes"], "episodes_per_hour": backends["local"], "backends": backends,
        "one_camera": one_camera,
        "wall_seconds": round(wall, 1), "categories": _rates(summary, "categories"),
        "strict": _rates(summary, "categories_strict"), "paper_stage2": _rates(paper, "categories"),
        "friction_sweep": sweep, "grasps": {c: t["grasps"] for c, t in summary["category_table"].items()},
        "paper_table_i": PAPER_TABLE_I, "seconds_by_stage": summary["seconds_by_stage"],
        "seconds_by_stage_without_cameras": paper["seconds_by_stage"], "images": images,
        "objects_failed": [n for n, o in summary["objects"].items() if "error" in o],
        "workers": args.workers, "variants": args.variants, "out": str(root)}))


if __name__ == "__main__":
    main()
