"""The main job end to end: success per category and validated episodes per hour on this machine.

Runs `slipdiff.pipeline.generate` on the built-in objects with the paper's protocol (24 variants
each) in a fresh folder, everything included (demos from the cache, deformation, IK, simulation,
rendering, dataset writing), and with --real also on the real meshes of ../shared/meshes (units
inferred, categories from their file names). Last line: one JSON object.
Run: python benchmarks/pipeline.py [--workers 2] [--variants 24] [--real]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from slipdiff import builtin_names
from slipdiff.pipeline import PAPER_TABLE_I, Source, generate

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variants", type=int, default=24)
    parser.add_argument("--real", action="store_true", help="also the real meshes in ../shared/meshes")
    parser.add_argument("--out", help="keep the run here (default: a temporary folder)")
    args = parser.parse_args()
    sources = [Source(n) for n in builtin_names()]
    if args.real:
        sources += [Source(p.stem, str(p), p.stem.split("_")[0]) for p in sorted(SHARED.glob("*.*")) if p.suffix != ".md"]
    out = Path(args.out or tempfile.mkdtemp(prefix="slipdiff-bench-")) / "run"
    t = time.perf_counter()
    summary = generate(sources, out, variants=args.variants, workers=args.workers)
    wall = time.perf_counter() - t
    for name, o in summary["objects"].items():
        print(name, json.dumps(o))
    print(json.dumps({"episodes": summary["episodes"], "episodes_per_hour": round(summary["episodes"] / wall * 3600, 1),
                      "wall_seconds": round(wall, 1), "categories": {c: round(100 * r, 1) for c, r in summary["categories"].items()},
                      "paper_table_i": PAPER_TABLE_I, "seconds_by_stage": summary["seconds_by_stage"],
                      "workers": args.workers, "variants": args.variants, "out": str(out)}))


if __name__ == "__main__":
    main()
