import numpy as np
import pytest
import torch

from slipdiff import BUILTINS, CATEGORIES, SlipdiffError, load_builtin

GRIPPER_OPENING = 0.08  # m


def test_every_category_of_the_paper_has_a_builtin():
    assert {b.category for b in BUILTINS.values()} == set(CATEGORIES)


@pytest.mark.parametrize("name", list(BUILTINS))
def test_builtin_is_a_watertight_solid_at_real_size_with_labels(name):
    mesh = load_builtin(name)
    tm = mesh.to_trimesh(input_units=True)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert mesh.units == "m" and mesh.category == BUILTINS[name].category
    assert 0.02 < max(tm.extents) < 0.25  # a hand-sized object, in metres
    assert min(tm.extents) < GRIPPER_OPENING  # something the fingers can close across
    assert mesh.labels and all(len(ids) > 10 for ids in mesh.labels.values())
    assert 1000 < mesh.num_vertices < 20000


def test_builtins_are_deterministic_and_copies_are_independent():
    a, b = load_builtin("mug"), load_builtin("mug")
    assert torch.equal(a.vertices, b.vertices)
    a.vertices += 1
    assert not torch.equal(a.vertices, load_builtin("mug").vertices)


def test_known_dimensions():
    mug = load_builtin("mug").to_trimesh(input_units=True)
    body = mug.vertices[mug.vertices[:, 0] < 0]  # the side away from the handle
    assert np.ptp(body[:, 1]) == pytest.approx(0.072, abs=2e-4)
    assert np.ptp(mug.vertices[:, 2]) == pytest.approx(0.095, abs=1e-6)
    screw = load_builtin("hex_screw")
    thread = screw.to_input_units(screw.vertices[screw.labels["thread"]])
    r = thread[:, :2].norm(dim=1)
    assert float(r.max()) == pytest.approx(0.006, abs=1e-5) and float(r.min()) == pytest.approx(0.005, abs=5e-5)
    gear = load_builtin("spur_gear").to_trimesh(input_units=True)
    assert np.ptp(gear.vertices[:, 0]) == pytest.approx(0.060, abs=1e-3)  # tip diameter m * (z + 2)


def test_unknown_builtin_names_the_choices():
    with pytest.raises(SlipdiffError, match="choose one of"):
        load_builtin("teapot")
