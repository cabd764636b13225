"""Shared fixtures: the real third-party meshes beside the checkout, and prepared built-ins."""

from pathlib import Path

import pytest

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.fail(f"real meshes expected at {SHARED_MESHES} (../shared/meshes beside the checkout)")
    return SHARED_MESHES
