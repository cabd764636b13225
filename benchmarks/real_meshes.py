"""The main job on the real meshes of other makers: success per object and per category.

Every real mesh (../shared/meshes and the fetched collection of `slipdiff.realmeshes`, units
inferred, categories from the file names and the catalogue) through `slipdiff.pipeline.generate` in
a fresh folder, --variants variants each, without cameras (the judge does not look at them): demo,
deformation, transfer, collision checks and the MuJoCo judge as the main job runs them. Per object:
validated variants, the strict rate (mapped contacts only: a replaced grasp counts as a failure),
what Stage 2 did to the grasps and the causes of failure, or, for an object without a demo, why (the
Franka hand cannot hold it, or no grasp held in simulation). Per category: strict success and
success with replaced grasps, over the variants simulated.
Last line: one JSON object.
Run: python benchmarks/real_meshes.py [--variants 6] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from slipdiff.pipeline import generate
from slipdiff.realmeshes import real_sources

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=6)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="keep the run here (default: a temporary folder)")
    args = parser.parse_args()
    sources = real_sources(SHARED)
    out = Path(args.out or tempfile.mkdtemp(prefix="slipdiff-real-")) / "run"
    t = time.perf_counter()
    summary = generate(sources, out, variants=args.variants, workers=args.workers, image_size=0, progress=False)
    wall = time.perf_counter() - t
    objects = {}
    for name, o in summary["objects"].items():
        if "error" in o:
            objects[name] = {"no_demo": o["error"]}
        else:
            objects[name] = {"validated": f"{o['successes']}/{o['variants']}", "strict": f"{o['strict_successes']}/{o['variants']}",
                             "grasps": o["grasps"], "failures": o["failures"]}
        print(name, json.dumps(objects[name]))
    variants = sum(o["variants"] for o in summary["objects"].values() if "error" not in o)
    strict = sum(o["strict_successes"] for o in summary["objects"].values() if "error" not in o)
    print(json.dumps({
        "objects": len(objects), "with_demo": sum("no_demo" not in o for o in objects.values()),
        "variants_simulated": variants, "strict_overall": round(100 * strict / max(variants, 1), 1),
        "strict": {c: round(100 * r, 1) for c, r in summary["categories_strict"].items()},
        "with_replacements": {c: round(100 * r, 1) for c, r in summary["categories"].items()},
        "no_demo": {n: o["no_demo"] for n, o in objects.items() if "no_demo" in o},
        "wall_seconds": round(wall, 1), "variants": args.variants, "workers": args.workers, "out": str(out)}))


if __name__ == "__main__":
    main()
