"""Arrays packed in one file, each compressed on its own with Zstandard: the main job's work files
(``OUT/work/OBJECT/variant_NNN.arrays``).

A packed file is a zip archive whose members are ``NAME.npy.zst``: NumPy's .npy bytes, compressed
at zstd's level 1 (the archive stores them as they are). Against zlib at its fastest level (the
.npz work files before run format 4) a mug episode with two 128-pixel cameras is stored in 0.087
instead of 0.313 core-seconds, the object points' placing included (`benchmarks/episode_cost.py`),
and the main job's work folder is half the size (390 against 759 MB, docs/benchmarks.md). A member
is read only when asked for, so an episode's record is read without its frames.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard

from .atomic import write_atomic
from .errors import SlipdiffError

SUFFIX = ".arrays"
MEMBER = ".npy.zst"
LEVEL = 1


def work_file(out, name: str, variant: int | None = None) -> Path:
    """Where the main job keeps variant `variant` of object `name` (None: the canonical object)."""
    stem = "canonical" if variant is None else f"variant_{variant:03d}"
    return Path(out) / "work" / name / (stem + SUFFIX)


@dataclass(frozen=True)
class Packed:
    """An array packed as a member of a packed file is (`pack`): a worker packs what it sends the
    driver, which writes it into the file as it is."""

    data: bytes

    def array(self) -> np.ndarray:
        return np.lib.format.read_array(io.BytesIO(zstandard.ZstdDecompressor().decompress(self.data)), allow_pickle=False)


def pack(value) -> Packed:
    """`value` as a packed file's member holds it: NumPy's .npy bytes at zstd's level LEVEL."""
    raw = io.BytesIO()
    np.lib.format.write_array(raw, np.asanyarray(value), allow_pickle=False)
    return Packed(zstandard.ZstdCompressor(level=LEVEL).compress(raw.getbuffer()))


def unpacked(value):
    """The array of a `Packed` value; any other value as it is."""
    return value.array() if isinstance(value, Packed) else value


def write_arrays(path, **arrays) -> Path:
    """Pack `arrays` (name -> array, or `Packed` as it is) into the file `path`, atomically."""

    def save(tmp: str) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
            for name, value in arrays.items():
                archive.writestr(name + MEMBER, (value if isinstance(value, Packed) else pack(value)).data)

    return write_atomic(path, save)


class PackedArrays:
    """The arrays of a packed file, read one at a time (`files`, `in`, `[name]`, like np.load's
    NpzFile); use it as a context manager, or call `close`."""

    def __init__(self, path):
        self.path = Path(path)
        try:
            self._archive = zipfile.ZipFile(self.path)
            self.files = [m[:-len(MEMBER)] for m in self._archive.namelist() if m.endswith(MEMBER)]
        except (OSError, zipfile.BadZipFile) as exc:
            raise SlipdiffError(f"{self.path} is not a readable packed file ({exc}); remove it to have it made again") from None

    def __contains__(self, name: str) -> bool:
        return name in self.files

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.files:
            raise KeyError(f"{name} is not in {self.path}")
        try:
            return Packed(self._archive.read(name + MEMBER)).array()
        except (zipfile.BadZipFile, zstandard.ZstdError, ValueError) as exc:
            raise SlipdiffError(f"{name} in {self.path} is corrupt ({exc}); remove the file to have it made again") from None

    def close(self) -> None:
        self._archive.close()

    def __enter__(self) -> PackedArrays:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_arrays(path) -> PackedArrays:
    """The packed file at `path` (see `PackedArrays`)."""
    return PackedArrays(path)
