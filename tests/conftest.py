"""Shared fixtures: the real third-party meshes beside the checkout, and prepared built-ins."""

from pathlib import Path

import pytest

import slipdiff.sim  # noqa: F401  (chooses MuJoCo's offscreen GL before any test imports mujoco)

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.fail(f"real meshes expected at {SHARED_MESHES} (../shared/meshes beside the checkout)")
    return SHARED_MESHES


def edit_context(name: str):
    """(mesh, regions, groups, frame) of a built-in object, what compile_edits takes."""
    from slipdiff import detect_regions, load_builtin
    from slipdiff.roles import name_regions, object_frame

    mesh = load_builtin(name)
    regions = detect_regions(mesh)
    groups = name_regions(mesh, regions, mesh.category)
    return mesh, regions, groups, object_frame(mesh, groups, regions)


@pytest.fixture(scope="session")
def nut_demo():
    """The built-in nut and its recorded source demonstration (recorded once per test session)."""
    from slipdiff import load_builtin
    from slipdiff.demo import record_demo

    mesh = load_builtin("hex_nut")
    return mesh, record_demo(mesh)


def scaled(mesh, sx: float, sy: float, sz: float):
    """Vertices (1, N, 3) of `mesh` scaled about its centre, with identity local frames."""
    import torch

    v = mesh.vertices
    centre = (v.min(0).values + v.max(0).values) / 2
    out = centre + (v - centre) * torch.tensor([sx, sy, sz], dtype=v.dtype)
    return out[None], torch.eye(3, dtype=v.dtype).expand(1, v.shape[0], 3, 3)
