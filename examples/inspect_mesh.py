"""Prepare a mesh (a file or a built-in name), list its slippable regions and save a picture.

    python examples/inspect_mesh.py ../shared/meshes/container_cup.stl cup_regions.png
"""

import sys

from slipdiff import detect_regions, load_object
from slipdiff.render import regions_picture

source = sys.argv[1] if len(sys.argv) > 1 else "mug"
picture = sys.argv[2] if len(sys.argv) > 2 else "regions.png"
mesh = load_object(source)
print(f"{mesh.name}: {mesh.num_vertices} vertices; repairs: {mesh.repairs or 'none'}")
for region in detect_regions(mesh):
    radius = getattr(region.fit, "radius", None)
    size = f" radius {radius * mesh.scale:.4g}" if radius else ""
    print(f"  {region.kind:<8} {region.name or '':<10} {len(region.vertices):>6} vertices{size}")
print("picture:", regions_picture(mesh, detect_regions(mesh), picture))
