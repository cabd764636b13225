"""Files written atomically: a temporary file beside the target, renamed into place, so a reader (or a
run killed half-way) sees the old file or the new one, never a part of one. Files get the usual
permissions (0666 less the umask, 0644 by default), not the 0600 of a bare temporary file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np


def _usual(mode: int = 0o666) -> int:
    """`mode` less the process's umask: what a plain open() or mkdir() would have given."""
    mask = os.umask(0)
    os.umask(mask)
    return mode & ~mask


def write_atomic(path, write: Callable[[str], None]) -> Path:
    """Call write(temporary_path) and rename the result to `path`; on error nothing is left behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _usual())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_text(path, text: str) -> Path:
    return write_atomic(path, lambda tmp: Path(tmp).write_text(text))


def write_json(path, data) -> Path:
    return write_text(path, json.dumps(data, indent=2))


def write_npz(path, **arrays) -> Path:
    """An .npz file of `arrays` (np.load reads it)."""
    return write_atomic(path, lambda tmp: np.savez(tmp, **arrays))


def usual_permissions(folder) -> None:
    """Every file under `folder` readable as the umask allows (lerobot leaves a video it appended to
    with a temporary file's 0600)."""
    mode = _usual()
    for path in Path(folder).rglob("*"):
        if path.is_file() and not path.is_symlink():
            os.chmod(path, mode)


def new_folder(parent, prefix: str) -> Path:
    """A fresh folder in `parent` (for building a dataset before it is swapped in), with the usual
    permissions (mkdtemp's are 0700)."""
    Path(parent).mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    os.chmod(folder, _usual(0o777))
    return folder
