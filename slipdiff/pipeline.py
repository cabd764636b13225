"""The main job that `slipdiff generate` runs: prepare and inspect objects, draw their regions, and
make slippage-preserving variants from the category presets.

Later stages (transfer, validation, datasets) extend this same function.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from tqdm import tqdm

from .augment import augment, write_variants
from .errors import SlipdiffError
from .objects import builtin_names, load_object
from .regions import detect_regions, mesh_summary
from .render import regions_picture


def generate(objects: list[str] | None = None, out: str | os.PathLike = "out", variants: int = 4,
             seed: int = 0, progress: bool = True) -> dict:
    """Prepare every object (default: all built-ins), segment it, make `variants` shape variants.

    Writes ``OUT/report/objects/NAME.png`` (regions coloured by kind), ``OUT/variants/NAME/`` (the
    `augment` output: PLY files, variants.json, a contact sheet) and ``OUT/report/objects.json``.
    An object that cannot be prepared or edited is listed with its error; the others go on.
    """
    out = Path(out)
    names = objects or builtin_names()
    summary: dict[str, dict] = {}
    for name in tqdm(names, desc="inspect objects", disable=not progress):
        try:
            mesh = load_object(name)
            regions = detect_regions(mesh)
        except SlipdiffError as exc:
            summary[name] = {"error": str(exc)}
            continue
        picture = regions_picture(mesh, regions, out / "report" / "objects" / f"{mesh.name}.png")
        summary[name] = mesh_summary(mesh, regions) | {"picture": str(picture.relative_to(out))}
        if variants and mesh.category:
            try:
                aug = augment(mesh, category=mesh.category, variants=variants, seed=seed, regions=regions)
            except SlipdiffError as exc:
                summary[name]["variants_error"] = str(exc)
                continue
            write_variants(aug, out / "variants" / mesh.name)
            summary[name]["variants"] = [v.summary() for v in aug.variants]
    write_json(out / "report" / "objects.json", summary)
    return summary


def write_json(path: Path, data) -> None:
    """Write JSON atomically (a temporary file renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".json", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)
