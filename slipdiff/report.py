"""The report of a `slipdiff generate` run: summary.json and an index.html to look at.

index.html shows the success table per category beside the paper's Table I, the failure causes per
object, each object's variants, and filmstrips of the trajectory on the canonical object and on
variants (approach, grasp, lift, carry, place), like the paper's Fig. 4 and 5.
"""

from __future__ import annotations

import html
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .render import filmstrip

MOMENTS = ("approach", "grasp", "lift", "carry", "place")


def _filmstrip(out: Path, name: str, outcomes: list) -> str | None:
    """Frames of the canonical rollout, the first successful variant and the first simulated failure."""
    work = out / "work" / name
    picks = [("canonical", work / "canonical.npz")]
    ok = next((k for k, c in enumerate(outcomes) if c is None), None)
    bad = next((k for k, c in enumerate(outcomes) if c not in (None, "ik", "collision")), None)
    picks += [(f"variant {k}: {'success' if c is None else c}", work / f"variant_{k:03d}.npz")
              for k, c in ((ok, None), (bad, outcomes[bad] if bad is not None else None)) if k is not None]
    rows = []
    for label, path in picks:
        if path.exists():
            with np.load(path) as e:
                if "frames" in e.files:
                    edit = json.loads(str(e["edit_set"]))["name"]
                    rows.append((label if edit == label else f"{label}\n{edit}", e["frames"][e["moments"]]))
    if not rows:
        return None
    picture = filmstrip(rows, out / "report" / "frames" / f"{name}.png", titles=list(MOMENTS))
    return str(picture.relative_to(out / "report"))


def write_report(out: Path, results: list, seconds: dict, wall: float) -> dict:
    """Write OUT/report/summary.json and OUT/report/index.html; return the summary.

    episodes_per_hour counts this run's validated episodes over its wall time, everything included.
    """
    from .pipeline import PAPER_TABLE_I, STAGES, success_table, write_json

    table = success_table(results)
    episodes = sum(o.get("successes", 0) for o in table["objects"].values())
    summary = {**table, "episodes": episodes, "wall_seconds": round(wall, 1),
               "episodes_per_hour": episodes / wall * 3600 if wall else 0.0,
               "seconds_by_stage": {s: round(seconds.get(s, 0.0), 2) for s in STAGES},
               "paper_table_i": PAPER_TABLE_I}
    write_json(out / "report" / "summary.json", summary)
    pictures = {r.name: _filmstrip(out, r.name, r.outcomes) for r in results if not r.error}
    _write_html(out / "report" / "index.html", summary, pictures, PAPER_TABLE_I)
    return summary


def _write_html(path: Path, summary: dict, pictures: dict, paper: dict) -> None:
    e = html.escape
    rows = "".join(f"<tr><td>{e(c)}</td><td>{100 * r:.1f} %</td><td>{paper.get(c, float('nan')):.1f} %</td></tr>"
                   for c, r in summary["categories"].items())
    objects = []
    for name, o in summary["objects"].items():
        if "error" in o:
            objects.append(f"<h3>{e(name)}</h3><p class=err>not processed: {e(o['error'])}</p>")
            continue
        causes = ", ".join(f"{e(k)}: {v}" for k, v in o["failures"].items()) or "none"
        block = [f"<h3>{e(name)} ({e(o['category'])})</h3>",
                 f"<p>{o['successes']} of {o['variants']} variants validated ({100 * o['success_rate']:.1f} %); "
                 f"failures: {causes}{'; ' + e(o['note']) if o.get('note') else ''}</p>",
                 f"<img src='objects/{e(name)}.png' alt='slippable regions of {e(name)}'>",
                 f"<img src='variants/{e(name)}/variants.png' alt='variants of {e(name)}'>"]
        if pictures.get(name):
            block.append(f"<img src='{e(pictures[name])}' alt='rollouts of {e(name)}'>")
        objects.append("\n".join(block))
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in summary["seconds_by_stage"].items())
    page = f"""<!doctype html><html><head><meta charset=utf-8><title>slipdiff report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 10px}}img{{max-width:100%;display:block;margin:8px 0}}.err{{color:#a00}}</style>
</head><body><h1>slipdiff: augmented demonstrations</h1>
<p>{summary['episodes']} validated episodes, {summary['episodes_per_hour']:.0f} per hour; time by stage: {e(stages)}.</p>
<h2>Success rate per category</h2>
<table><tr><th>category</th><th>slipdiff</th><th>paper, Table I</th></tr>{rows}</table>
<h2>Objects</h2>{''.join(objects)}</body></html>"""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".html", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(page)
    os.replace(tmp, path)
