"""Gradient-based shape search (`slipdiff.search.fit_shape`): an edit's parameters recovered from the
shape they make, through the solver's implicit gradients."""

import pytest
import torch
import trimesh

from slipdiff.augmenter import Augmenter
from slipdiff.demo import object_points
from slipdiff.deform import SlippageSolver
from slipdiff.edits import compile_edits
from slipdiff.errors import SlipdiffError
from slipdiff.search import fit_shape


@pytest.fixture(scope="module")
def nut():
    return Augmenter("hex_nut")


def _scan(aug, point, count=2048):
    """`count` random points on the surface of a parameter point's shape (solved well past the default
    tolerance), object frame, metres: a target sampled apart from anything the search uses."""
    c = compile_edits(aug.mesh, aug.regions, aug.groups, aug.frame, aug.space.edit_set(point))
    shape = SlippageSolver(aug.mesh.vertices, aug.mesh.faces, c.constraints).solve(c.targets, iterations=600, tol=1e-8)
    surface = trimesh.Trimesh(object_points(aug.mesh, shape.vertices[0]), aug.mesh.faces.numpy(), process=False)
    return trimesh.sample.sample_surface(surface, count, seed=5)[0]


def test_a_shape_made_by_the_space_is_fitted_by_the_family_and_values_that_made_it(nut):
    """Of the nut's three families, each fitted from the middle of its range to 2,048 points sampled on
    a nut 1.17 times as high, the height family wins with that height (measured: 1.169994, 2.6e-8 m
    from the points; the other two families 0.87 and 0.91 mm)."""
    fit = fit_shape(nut, _scan(nut, {"family": "height", "height": 1.17}))
    assert fit.params["family"] == "height"
    assert fit.params["height"] == pytest.approx(1.17, abs=1e-4)
    assert fit.distance < 1e-6 and fit.history[0] > 1e-4  # it moved from the range's middle (1.0)
    assert min(d for f, d in fit.by_family.items() if f != "height") > 5e-4
    assert fit.vertices.shape == nut.mesh.vertices.shape and fit.inverted_faces == 0


def test_bad_input_to_the_shape_search_is_a_clear_error(nut):
    with pytest.raises(SlipdiffError, match=r"surface points \(M, 3\)"):
        fit_shape(nut, torch.zeros(10, 2))
    with pytest.raises(SlipdiffError, match="no family twist; it has"):
        fit_shape(nut, torch.zeros(10, 3), families=["twist"])
