"""The report of a `slipdiff generate` run: summary.json and one self-contained index.html (with its
pictures in the folder beside it).

index.html shows the success table per category beside the paper's Table I (strict: mapped contacts
only; with replaced grasps; the grasps kept, adjusted, raised and replaced), the thresholds and
physical parameters of the judge and where they differ from the paper's protocol, the dataset (path,
features, episodes, size), and per object: its regions, its variants, filmstrips of the canonical
and variant rollouts from both cameras (approach, grasp, lift, carry, place, like the paper's Fig. 4
and 5) and a table of every variant with its verdict and figures.
"""

from __future__ import annotations

import html
import json
from collections import Counter
from pathlib import Path

import numpy as np

from .atomic import write_json, write_text
from .packed import read_arrays, work_file
from .render import filmstrip
from .sim import criteria, scene
from .sim.criteria import CAUSES
from .transfer import GRASP_CHANGES

MOMENTS = ("approach", "grasp", "lift", "carry", "place")
PAPER_TABLE_I = {"gear": 91.7, "fastener": 87.5, "bracket": 95.8, "container": 87.5}
# seconds per stage; preparing an object (demo to IK) runs beside the rollouts and the dataset writer
# in a thread beside both: write_wait is what is left of the writing after the last rollout
STAGES = ("demo", "deform", "transfer", "ik", "pictures", "simulate", "write", "write_wait")


def _rates(records: list[dict]) -> dict:
    """Successes of a list of variant records: all, strict (mapped contacts: the grasp not replaced),
    and the grasp changes."""
    n = len(records)
    successes = sum(r["success"] for r in records)
    strict = sum(r["success"] and r["grasp"] != "replaced" for r in records)
    grasps = Counter(r["grasp"] for r in records)
    return {"variants": n, "successes": successes, "success_rate": successes / n if n else 0.0,
            "strict_successes": strict, "strict_success_rate": strict / n if n else 0.0,
            "grasps": {g: grasps.get(g, 0) for g in GRASP_CHANGES}}


def success_table(results: list) -> dict:
    """Per object and per category: variants, successes, the rates, grasp changes, failure causes."""
    objects, by_category = {}, {}
    for r in results:
        extra = ({"note": r.note} if r.note else {}) | ({"dropped": r.dropped} if r.dropped else {})
        if r.error:
            objects[r.name] = {"category": r.category, "error": r.error} | extra
            continue
        failures = Counter(v["cause"] for v in r.records if v["cause"] is not None)
        objects[r.name] = {"category": r.category, **_rates(r.records),
                           "failures": {c: failures[c] for c in CAUSES if failures.get(c)}} | extra
        by_category.setdefault(r.category, []).extend(r.records)
    categories = {c: _rates(records) for c, records in by_category.items()}
    return {"objects": objects, "categories": {c: t["success_rate"] for c, t in categories.items()},
            "categories_strict": {c: t["strict_success_rate"] for c, t in categories.items()},
            "category_table": categories}


def judge_settings(config: dict) -> list[tuple[str, str, str]]:
    """(what, here, the paper) for every threshold and physical parameter of the run."""
    return [
        ("simulator and demonstrations", "MuJoCo, a scripted expert's demo per object", "Genesis, a recorded demo per object"),
        ("Stage 2", config["stage2"] + (" (re-centred, turned, widened, raised or replaced where needed)"
                                        if config["stage2"] == "slipdiff" else " (the hand keeps its pose on the object)"),
         "the hand keeps its pose relative to the object"),
        ("force closure", f"both pads touch in every held frame, contact normals within arctan({config['friction']:g}) = "
         f"{np.degrees(np.arctan(config['friction'])):.1f} deg of the closing axis, pads within "
         f"{criteria.CONTACT_TOLERANCE * 100:g} cm of the mapped contacts at closing", "force closure on the mapped contacts"),
        ("lift", f"{criteria.LIFT_HEIGHT * 100:g} cm (from {100 * (criteria.LIFT_HEIGHT - criteria.LIFT_TOLERANCE):g} cm)",
         "20 cm"),
        ("slip", f"the object moves in the hand by at most {criteria.SLIP_TRANSLATION * 100:g} cm and "
         f"{criteria.SLIP_ROTATION:g} rad from closing, in every held frame", "without slip"),
        ("placement", f"centre within {criteria.PLACEMENT_TOLERANCE * 100:g} cm and orientation within "
         f"{np.degrees(criteria.PLACEMENT_ANGLE):g} deg of the goal", "within 2 cm of the target pose"),
        ("friction", f"fingers {config['friction']:g}, table {scene.TABLE_FRICTION:g} (as run), torsional "
         f"{scene.TORSIONAL_FRICTION:g}", "not stated"),
        ("object", f"density {scene.DENSITY:g} kg/m^3, contact time constant {scene.CONTACT_SOLREF[0] * 1000:g} ms",
         "not stated"),
        ("collisions before simulation", "every arm link, the hand and the fingers against the object and the table",
         "joint-limit and collision checks"),
    ]


def dataset_info(root: Path | None) -> dict | None:
    """Path, features, episodes and size of a LeRobot dataset folder."""
    if root is None or not (root / "meta" / "info.json").is_file():
        return None
    info = json.loads((root / "meta" / "info.json").read_text())
    size = sum(f.stat().st_size for f in root.resolve().rglob("*") if f.is_file())
    return {"path": str(root), "episodes": info["total_episodes"], "frames": info["total_frames"], "bytes": size,
            "features": {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in info["features"].items()}}


def rollout_frames(out: Path, name: str, records: list) -> str | None:
    """Draw frames of object `name`'s canonical rollout, its first successful variant and its first
    simulated failure, each from the front and the wrist camera (from OUT/work); the picture's path
    relative to OUT/report, None without cameras."""
    picks = [("canonical", work_file(out, name))]
    ok = next((r["variant"] for r in records if r["success"]), None)
    bad = next((r for r in records if not r["success"] and r["cause"] not in ("ik", "collision")), None)
    if ok is not None:
        picks.append((f"variant {ok}: success", work_file(out, name, ok)))
    if bad is not None:
        picks.append((f"variant {bad['variant']}: {bad['cause']}", work_file(out, name, bad["variant"])))
    rows = []
    for label, path in picks:
        if not path.exists():
            continue
        with read_arrays(path) as e:
            if "moments" not in e.files:
                continue
            edit = json.loads(str(e["edit_set"]))["name"]
            # the rows of the moments' frames: the canonical's cameras rendered those frames only
            rendered = e["image_frames"] if "image_frames" in e.files else None
            at = e["moments"] if rendered is None else np.searchsorted(rendered, e["moments"])
            for camera in scene.CAMERAS:
                if f"images_{camera}" in e.files:
                    rows.append((f"{label if edit == label else label + chr(10) + edit}\n({camera})",
                                 e[f"images_{camera}"][at]))
    if not rows:
        return None
    picture = filmstrip(rows, out / "report" / "frames" / f"{name}.png", titles=list(MOMENTS))
    return str(picture.relative_to(out / "report"))


def write_report(out: Path, results: list, seconds: dict, wall: float, config: dict, dataset: Path | None,
                 backend: dict) -> dict:
    """Write OUT/report/summary.json and OUT/report/index.html; return the summary.

    episodes_per_hour counts this run's validated episodes over its wall time, everything included.
    """
    table = success_table(results)
    episodes = sum(o.get("successes", 0) for o in table["objects"].values())
    summary = {**table, "episodes": episodes, "wall_seconds": round(wall, 1),
               "episodes_per_hour": episodes / wall * 3600 if wall else 0.0,
               "seconds_by_stage": {s: round(seconds.get(s, 0.0), 2) for s in STAGES},
               "paper_table_i": PAPER_TABLE_I, "stage2": config["stage2"], "friction": config["friction"],
               "dataset": dataset_info(dataset), "backend": backend}
    write_json(out / "report" / "summary.json", summary)
    pictures = {r.name: r.filmstrip for r in results if not r.error}
    records = {r.name: r.records for r in results if not r.error}
    write_text(out / "report" / "index.html", _page(summary, pictures, records, config))
    return summary


def _variant_rows(records: list) -> str:
    e = html.escape

    def number(f, key, scale=1.0, unit="", digits=1):
        return f"{f[key] * scale:.{digits}f}{unit}" if key in f else ""

    rows = []
    for r in records:
        f = r["figures"]
        verdict = "validated" if r["success"] else e(str(r["cause"]))
        if f.get("collision_link"):
            verdict += f" ({e(f['collision_link'])} / {e(f['collision_with'])})"
        rows.append(f"<tr class={'ok' if r['success'] else 'bad'}><td>{r['variant']}</td><td>{e(r['edit_set'])}</td>"
                    f"<td>{verdict}</td><td>{e(r['grasp'])}</td><td>{number(f, 'lift_m', 100)}</td>"
                    f"<td>{number(f, 'slip_transport_m', 1000) or number(f, 'slip_lift_m', 1000)}</td>"
                    f"<td>{number(f, 'placement_error_m', 1000)}</td><td>{number(f, 'placement_angle_rad', 180 / np.pi)}</td>"
                    f"<td>{number(f, 'contact_offset_m', 1000)}</td><td>{number(f, 'cone_angle_deg')}</td></tr>")
    head = ("<tr><th>#</th><th>edit set</th><th>verdict</th><th>grasp</th><th>lift cm</th><th>slip mm</th>"
            "<th>placement mm</th><th>angle deg</th><th>contact offset mm</th><th>cone deg</th></tr>")
    return f"<table class=variants>{head}{''.join(rows)}</table>"


def _page(summary: dict, pictures: dict, records: dict, config: dict) -> str:
    e = html.escape
    rows = "".join(
        f"<tr><td>{e(c)}</td><td>{100 * t['strict_success_rate']:.1f} %</td><td>{100 * t['success_rate']:.1f} %</td>"
        f"<td>{PAPER_TABLE_I.get(c, float('nan')):.1f} %</td>"
        f"<td>{', '.join(f'{g} {n}' for g, n in t['grasps'].items())}</td></tr>"
        for c, t in summary["category_table"].items())
    settings = "".join(f"<tr><td>{e(a)}</td><td>{e(b)}</td><td>{e(c)}</td></tr>" for a, b, c in judge_settings(config))
    data = summary["dataset"]
    dataset = "<p>No dataset yet: no episode validated.</p>"
    if data:
        features = ", ".join(f"{e(k)} ({v['dtype']} {'x'.join(map(str, v['shape']))})" for k, v in data["features"].items())
        dataset = (f"<p>{e(data['path'])}: {data['episodes']} episodes, {data['frames']} frames, "
                   f"{data['bytes'] / 1e6:.1f} MB (LeRobot v3.0). Features: {features}.</p>")
    objects = []
    for name, o in summary["objects"].items():
        if "error" in o:
            objects.append(f"<h3>{e(name)}</h3><p class=err>not processed: {e(o['error'])}</p>")
            continue
        causes = ", ".join(f"{e(k)}: {v}" for k, v in o["failures"].items()) or "none"
        block = [f"<h3>{e(name)} ({e(o['category'])})</h3>",
                 f"<p>{o['successes']} of {o['variants']} variants validated ({100 * o['success_rate']:.1f} %; strict, "
                 f"on the mapped contacts: {100 * o['strict_success_rate']:.1f} %); failures: {causes}"
                 f"{'; ' + e(o['note']) if o.get('note') else ''}</p>",
                 *[f"<p class=err>no variant: {e(c['reason'])}; "
                   f"{'made ' + repr(c['replaced_by']) + ' instead' if c['replaced_by'] else 'no edit set left to draw'}</p>"
                   for c in o.get("dropped", [])],
                 f"<img src='objects/{e(name)}.png' alt='slippable regions of {e(name)}'>",
                 f"<img src='variants/{e(name)}/variants.png' alt='variants of {e(name)}'>"]
        if pictures.get(name):
            block.append(f"<img src='{e(pictures[name])}' alt='rollouts of {e(name)}'>")
        block.append(_variant_rows(records[name]))
        objects.append("\n".join(block))
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in summary["seconds_by_stage"].items())
    stages += (f"; deformation and IK on {summary['backend']['device']}, rollouts on the {summary['backend']['name']} "
               f"backend, {summary['backend']['workers']} workers")
    return f"""<!doctype html><html><head><meta charset=utf-8><title>slipdiff report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse;margin:8px 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}img{{max-width:100%;display:block;margin:8px 0}}
.err{{color:#a00}}tr.bad td{{background:#fbeaea}}</style>
</head><body><h1>slipdiff: augmented demonstrations</h1>
<p>{summary['episodes']} validated episodes, {summary['episodes_per_hour']:.0f} per hour; time by stage: {e(stages)}.</p>
<h2>Success rate per category</h2>
<table><tr><th>category</th><th>strict (mapped contacts)</th><th>with replaced grasps</th><th>paper, Table I</th>
<th>grasps</th></tr>{rows}</table>
<h2>How success is judged, and where it differs from the paper</h2>
<table><tr><th></th><th>here</th><th>the paper</th></tr>{settings}</table>
<h2>Dataset</h2>{dataset}
<h2>Objects</h2>{''.join(objects)}</body></html>"""
