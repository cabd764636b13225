"""Shared fixtures: the real third-party meshes beside the checkout, and prepared built-ins.

The suite runs numpy's vector code at AVX2 at most (`make test` sets NPY_ENABLE_CPU_FEATURES; a
numpy running its AVX-512 code is refused here): with AVX-512 numpy's sorts order equal keys
otherwise, the mesh repairs hand MeshLab's remeshing the same faces in another order, and the
remeshed meshes the tests were measured on come out otherwise (docs/method.md).
"""

from pathlib import Path

import pytest

import slipdiff.sim  # noqa: F401  (chooses MuJoCo's offscreen GL before any test imports mujoco)
from slipdiff.cache import numpy_features

if b"AVX512" in numpy_features():
    raise RuntimeError("numpy runs its AVX-512 code, with which the remeshed meshes the tests were measured on come out "
                       "otherwise: run the suite with `make test`, or set NPY_ENABLE_CPU_FEATURES as the Makefile does")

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
