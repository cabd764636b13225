"""Where slipdiff keeps what it computes once per object and reuses across runs and processes (demos,
convex parts, regions, fetched real meshes): $SLIPDIFF_CACHE or ~/.cache/slipdiff."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """$SLIPDIFF_CACHE or ~/.cache/slipdiff."""
    return Path(os.environ.get("SLIPDIFF_CACHE", Path.home() / ".cache" / "slipdiff"))
