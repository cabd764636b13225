"""One demonstration, four shape variants: transfer, IK, MuJoCo validation and a filmstrip.

Records (or takes from the cache) the scripted demo of a built-in object, makes four variants from
its category preset, transfers the demo (Stage 1 + Stage 2 + IK), replays every variant in MuJoCo
with the camera on, prints each verdict and writes a filmstrip of key moments (like the paper's
Fig. 4 and 5).

    python examples/transfer_demo.py [NAME] [out.png]
"""

import sys

import torch

from slipdiff import load_builtin
from slipdiff.augment import augment
from slipdiff.demo import cached_demo, object_points
from slipdiff.render import filmstrip
from slipdiff.sim import convex_parts, embed_parts
from slipdiff.sim.validate import validate_variant
from slipdiff.transfer import check_collisions, solve_joints, transfer

name = sys.argv[1] if len(sys.argv) > 1 else "mug"
out_png = sys.argv[2] if len(sys.argv) > 2 else f"transfer_{name}.png"
mesh = load_builtin(name)
demo = cached_demo(mesh)
aug = augment(mesh, category=mesh.category, variants=4, seed=1)
vertices = torch.cat([mesh.vertices[None], torch.stack([v.vertices for v in aug.variants])])
frames = torch.cat([torch.eye(3, dtype=torch.float64).expand(1, mesh.num_vertices, 3, 3),
                    torch.stack([v.rotations for v in aug.variants])])
labels = ["canonical"] + [v.edit_set.name for v in aug.variants]

out = transfer(demo, mesh, vertices, frames)
out.collision = check_collisions(demo, mesh, vertices, out)
solve_joints(demo, out)
canonical, faces = object_points(mesh), mesh.faces.numpy()
parts = embed_parts(convex_parts(canonical, faces), canonical, faces)
moments = {"approach": demo.phases.closed - 30, "grasp": demo.phases.closed, "lift": demo.phases.lifted,
           "carry": (demo.phases.lifted + demo.phases.lowered) // 2, "place": demo.phases.end}
rows = []
for b, label in enumerate(labels):
    verdict, rollout = validate_variant(demo, parts, object_points(mesh, vertices[b]), out, b, image_size=160)
    print(f"{label:<32} {'success' if verdict.success else 'failed: ' + verdict.cause}")
    if rollout is not None:
        rows.append((f"{label}\n{'ok' if verdict.success else verdict.cause}", rollout.images["front"][list(moments.values())]))
print("wrote", filmstrip(rows, out_png, titles=list(moments)))
