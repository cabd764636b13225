"""Where slipdiff keeps what it computes once per object and reuses across runs and processes (demos,
convex parts, built-in objects, regions, fetched real meshes): $SLIPDIFF_CACHE or ~/.cache/slipdiff."""

from __future__ import annotations

import hashlib
import os
import pickle
import re
from pathlib import Path
from typing import Callable, TypeVar

from .atomic import write_atomic

T = TypeVar("T")


def cache_dir() -> Path:
    """$SLIPDIFF_CACHE or ~/.cache/slipdiff."""
    return Path(os.environ.get("SLIPDIFF_CACHE", Path.home() / ".cache" / "slipdiff"))


def code_digest(*modules) -> bytes:
    """The source files of `modules`, for a cache key: what they compute is found again once they change."""
    return b"".join(Path(m.__file__).read_bytes() for m in modules)


def numpy_features() -> bytes:
    """The vector code numpy dispatches to on this machine (as NPY_ENABLE_CPU_FEATURES leaves it), for
    a cache key where a result depends on it (numpy's AVX-512 sorts order equal keys otherwise)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return repr([name for name in __cpu_dispatch__ if __cpu_features__[name]]).encode()


def cached(folder: str, name: str, key: bytes, compute: Callable[[], T]) -> T:
    """compute(), kept on disk in the cache's `folder` (a pickle named `name` and a hash of `key`, which
    must hold all the result depends on: its inputs and, with `code_digest`, the code that computes
    it). A file that cannot be read is computed again; a new one is written atomically."""
    readable = re.sub(r"[^A-Za-z0-9_.-]", "_", name)[:64]  # a mesh file's name, say, made safe for a file name
    path = cache_dir() / folder / f"{readable}-{hashlib.sha256(key).hexdigest()[:24]}.pkl"
    if path.exists():
        try:
            return pickle.loads(path.read_bytes())
        except Exception:  # noqa: BLE001 -- a cache: whatever went wrong, the result is computed again
            pass
    result = compute()
    write_atomic(path, lambda tmp: Path(tmp).write_bytes(pickle.dumps(result)))
    return result
