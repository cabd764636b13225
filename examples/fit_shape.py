"""Gradient-based shape search: which of the built-in nut's variants is a given shape?

Samples points on a nut of hidden proportions (the bore enlarged 1.13 times, or what the command line
asks for), then fits every family of the nut's parameter space to them through the solver's gradients
(`slipdiff.search.fit_shape`) and prints how well each family fits and what it found.

    python examples/fit_shape.py [FAMILY VALUE_NAME VALUE]    # e.g. height height 1.2
"""

import sys

import trimesh

from slipdiff.augmenter import Augmenter
from slipdiff.deform import SlippageSolver
from slipdiff.demo import object_points
from slipdiff.edits import compile_edits
from slipdiff.search import fit_shape


def hidden_shape_points(aug: Augmenter, point: dict, count: int = 2048):
    """`count` points on the surface of the shape of `point`, in the object's frame (metres)."""
    c = compile_edits(aug.mesh, aug.regions, aug.groups, aug.frame, aug.space.edit_set(point))
    shape = SlippageSolver(aug.mesh.vertices, aug.mesh.faces, c.constraints).solve(c.targets, iterations=600, tol=1e-8)
    surface = trimesh.Trimesh(object_points(aug.mesh, shape.vertices[0]), aug.mesh.faces.numpy(), process=False)
    return trimesh.sample.sample_surface(surface, count, seed=1)[0]


if __name__ == "__main__":
    family, name, value = sys.argv[1:4] if len(sys.argv) == 4 else ("bore, flats kept", "scale", "1.13")
    nut = Augmenter("hex_nut")
    hidden = {"family": family, name: float(value)}
    fit = fit_shape(nut, hidden_shape_points(nut, hidden), progress=True)
    print(f"hidden: {hidden}")
    for fam, distance in sorted(fit.by_family.items(), key=lambda kv: kv[1]):
        print(f"  {fam:20s} fits within {1e6 * distance:.2f} micrometres (root mean square)")
    print(f"found:  {fit.params} ({fit.inverted_faces} inverted faces)")
