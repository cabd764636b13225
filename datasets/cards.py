"""Write datasets/README.md: how to build, load and push the source and augmented datasets, and a card
per built-in object (its category, its preset's parameter space, its source demo's figures).

Run: python datasets/cards.py [--check]   (--check: exit 1 when README.md is not what this writes,
the measured line of each card aside: a built-in remeshed on another machine can have a few vertices
more or less, and its demo, with coacd's parts not bit for bit the same, lands a millimetre elsewhere)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from slipdiff.augmenter import Augmenter
from slipdiff.objects import BUILTINS

README = Path(__file__).with_name("README.md")
DEMO_LINE = "Measured when this page was written:"

HEAD = """# datasets/

The built-in canonical objects, their source demonstrations and the datasets made from them. This
page is written by `python datasets/cards.py` (a test checks that it is current).

The objects are made by the project's own parametric generators in `slipdiff/objects.py` (manifold3d
solids, metres), deterministically on first use: nothing here is downloaded. Their source
demonstrations are recorded by the set-up (`slipdiff demo --all`): the scripted expert's
pick-and-place in MuJoCo, kept in the cache (`~/.cache/slipdiff/demos` or `$SLIPDIFF_CACHE`).

## Build, load, push

```bash
slipdiff demo mug --out mug_source                 # a source demo: LeRobot v3.0, one episode, meta/slipdiff.json
slipdiff generate --objects mug --out out          # the augmented dataset: out/dataset (validated variants)
slipdiff push out --repo-id USER/slipdiff-mug      # to the Hugging Face Hub, through lerobot's push_to_hub
```

```python
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("slipdiff/augmented", root="out/dataset", delta_timestamps={"action": [0.0, 0.05, 0.1]})

from slipdiff.transforms import SlippageAugment, AugmentedWindows   # new shapes on the fly instead
windows = AugmentedWindows(SlippageAugment("mug_source"), horizon=10)
```

Frames carry `observation.state`, `action` (the next frame's targets), `observation.object_pose`,
`observation.object_points` (256 surface points of the object, the same points on every variant),
and in augmented datasets the front and wrist cameras, the edit set and the success flag.

## The built-in objects
"""


def card(name: str) -> str:
    aug = Augmenter(name)
    spec = BUILTINS[name]
    demo = aug.demo.figures
    rows = "".join(f"| {family.name} | {', '.join(f'{k} {lo:g} to {hi:g}' for k, (lo, hi) in family.ranges.items()) or '-'} "
                   f"| {sum(p['family'] == family.name for p in aug.space.points)} |\n"
                   for family in aug.space.families.values())
    return (f"\n### {name}\n\n{spec.description}. Category {spec.category}; regions {', '.join(sorted(aug.groups))}.\n"
            f"{DEMO_LINE} {aug.mesh.num_vertices} vertices; the source demo's grasp {1000 * aug.demo.width:.1f} mm wide, lifted "
            f"{100 * demo['lift_m']:.1f} cm, placed {1000 * demo['placement_error_m']:.1f} mm from the goal "
            f"(pads {1000 * demo['contact_offset_m']:.1f} mm from the planned contacts).\n\n"
            f"| preset family | value ranges | preset points |\n|---|---|---|\n{rows}")


def page() -> str:
    return HEAD + "".join(card(name) for name in BUILTINS)


def _structure(page_text: str) -> list[str]:
    return [line for line in page_text.splitlines() if not line.startswith(DEMO_LINE)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = page()
    if args.check:
        if _structure(README.read_text()) != _structure(text):
            print("datasets/README.md is out of date: run python datasets/cards.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(text)
    print(f"wrote {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
