"""The paper's Fig. 2 on the built-in mug: axis-aligned scaling against the slippage-preserving variant.

Both make the mug 20 % wider. Scaling widens the handle and thickens the wall with it; slipdiff moves
the wall out, keeps the wall thickness and leaves the handle's shape as it was. Writes fig2_mug.png
and prints the measured wall thickness and handle shape change of each.

    python examples/fig2_mug.py [out.png]
"""

import sys

import numpy as np
import torch

from slipdiff import load_builtin
from slipdiff.augment import augment, compile_all
from slipdiff.edits import EditSet, Radial
from slipdiff.fit import fit_cylinder
from slipdiff.quality import shape_change, axis_scaling
from slipdiff.render import save_panels

out = sys.argv[1] if len(sys.argv) > 1 else "fig2_mug.png"
mug = load_builtin("mug")
wider = EditSet("wider x1.2", (Radial("wall", 1.2), Radial("inner_wall", 1.2, shift_of="wall")))
aug = augment(mug, [wider])
scaled = axis_scaling(mug, compile_all(aug)[0], aug.frame)
ours = aug.variants[0].vertices
handle = torch.unique(torch.cat([r.vertices for r in aug.groups["handle"]]))
wall, inner = aug.groups["wall"][0], aug.groups["inner_wall"][0]
colours = np.where(np.isin(mug.faces.numpy(), handle.numpy()).all(axis=1), "#dd8452", "#4c72b0")
panels = []
for title, v in (("canonical", mug.vertices), ("axis-aligned scaling x1.2", scaled), ("slipdiff: wall x1.2", ours)):
    thickness = (fit_cylinder(v[wall.vertices]).radius - fit_cylinder(v[inner.vertices]).radius) * mug.scale * 1000
    change = shape_change(mug.vertices[handle], v[handle]) * 100
    print(f"{title:<28} wall thickness {thickness:.2f} mm, handle shape change {change:.1f} % of its size")
    panels.append({"vertices": v.numpy(), "faces": mug.faces.numpy(), "colours": colours,
                   "title": f"{title}\nwall {thickness:.1f} mm, handle change {change:.1f} %"})
print("picture:", save_panels(panels, out, columns=3, title="direct scaling distorts the handle; slipdiff keeps it"))
