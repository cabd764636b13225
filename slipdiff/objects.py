"""Built-in canonical objects: the project's own parametric generators, at real sizes in metres.

One object or more per category of the paper, each a watertight manifold3d solid with named
semantic regions (vertex ids) that the generator knows from its own dimensions. The Panda's fingers
open to 8 cm, so every object has a part narrower than that to hold.
"""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from typing import Callable

import manifold3d as mf
import numpy as np
import torch
import trimesh

from . import mesh as mesh_module
from .cache import cached, code_digest, numpy_features
from .defaults import CATEGORIES
from .errors import SlipdiffError
from .mesh import Mesh, prepare, remesh

MM = 1e-3


@dataclass(frozen=True)
class Builtin:
    name: str
    category: str
    build: Callable[[], tuple[mf.Manifold, Callable[[np.ndarray], dict[str, np.ndarray]]]]
    description: str
    remesh: float | None = None  # m: isotropic remeshing to this edge length (flat faces fanned from holes)
    freeform: tuple[str, ...] = ()  # labels with no primitive surface: a helicoid's flanks are no cylinders or spheres


def _near(x: np.ndarray, value: float, tol: float = 0.05 * MM) -> np.ndarray:
    return np.abs(x - value) < tol


def _radius(p: np.ndarray, centre=(0.0, 0.0), axes=(0, 1)) -> np.ndarray:
    return np.hypot(p[:, axes[0]] - centre[0], p[:, axes[1]] - centre[1])


ROOT_BAND = 1.0 * MM


def _spur_gear(teeth: int = 18, module: float = 3 * MM, width: float = 15 * MM, bore: float = 6 * MM):
    """Spur gear with involute teeth (20 degree pressure angle) and a central bore."""
    rp = module * teeth / 2
    ra, rf, rb = rp + module, rp - 1.25 * module, rp * np.cos(np.radians(20))
    inv = lambda a: np.tan(a) - a  # noqa: E731 (the involute function)
    half = np.pi / (2 * teeth) + inv(np.arccos(rb / rp))  # half tooth angle at the base circle
    radii = np.linspace(max(rb, rf), ra, 8)
    flank = half - inv(np.arccos(rb / radii))  # angle of the flank at each radius
    outline = []
    for k in range(teeth):
        c = 2 * np.pi * k / teeth
        pts = [(rf, c - half - 0.35 * np.pi / teeth)] + [(r, c - a) for r, a in zip(radii, flank)]
        pts += [(r, c + a) for r, a in zip(radii[::-1], flank[::-1])] + [(rf, c + half + 0.35 * np.pi / teeth)]
        outline += [(r * np.cos(t), r * np.sin(t)) for r, t in pts]
    body = mf.CrossSection([np.array(outline)]).extrude(width)
    solid = (body - mf.Manifold.cylinder(3 * width, bore, circular_segments=48).translate([0, 0, -width])).refine_to_length(2.5 * MM)

    def labels(p):
        # the teeth start a band above the root circle, so that no edge across the root land joins two
        r = _radius(p)
        return {"bore": np.flatnonzero(_near(r, bore, 0.2 * MM)), "teeth": np.flatnonzero(r > rf + ROOT_BAND),
                "body": np.flatnonzero((r <= rf + ROOT_BAND) & ~_near(r, bore, 0.2 * MM))}

    return solid, labels


def _hex_screw(major: float = 6 * MM, pitch: float = 1.75 * MM, depth: float = 1.0 * MM, length: float = 50 * MM,
               thread_length: float = 30 * MM, head_af: float = 18 * MM, head_h: float = 7.5 * MM):
    """Hex-head screw (M12 x 50) with a helical V thread on its lower 30 mm, standing on its tip."""
    head = mf.Manifold.cylinder(head_h, head_af / np.sqrt(3), circular_segments=6).translate([0, 0, length - 1 * MM])
    solid = _threaded_rod(major, pitch, depth, length, thread_length) + head.refine_to_length(3 * MM)

    def labels(p):
        r, z = _radius(p), p[:, 2]
        return {"thread": np.flatnonzero((z < thread_length) & (r > major - depth - 0.05 * MM) & (r < major + 1e-6)),
                "shank": np.flatnonzero((z >= thread_length) & (z < length) & _near(r, major)),
                "head": np.flatnonzero(z >= length - 1e-6)}

    return solid, labels


def _threaded_rod(major, pitch, depth, length, thread_length, columns: int = 32, per_pitch: int = 8) -> mf.Manifold:
    """A rod whose side is a grid laid along the helix, so thread crests and roots follow mesh edges.

    Row j of column i sits at z = j * pitch / per_pitch + pitch * i / columns (clamped to the rod),
    so a row is a helix of the thread's pitch and the V groove depends on the row alone.
    """
    step = pitch / per_pitch
    rows = np.arange(-per_pitch - 1, int(np.ceil(length / step)) + 2)
    i, j = np.meshgrid(np.arange(columns), rows, indexing="ij")
    theta = 2 * np.pi * i / columns
    z = np.clip(j * step + pitch * i / columns, 0.0, length)
    phase = (z / pitch - i / columns) % 1.0
    fade = np.clip((thread_length - z) / pitch, 0.0, 1.0)  # run-out over the last pitch
    r = major - depth * (1 - np.abs(2 * phase - 1)) * fade
    side = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=-1).reshape(-1, 3)
    idx = np.arange(columns * len(rows)).reshape(columns, len(rows))
    nxt = np.roll(idx, -1, axis=0)
    nxt[-1] = np.roll(idx[0], -per_pitch)  # the seam joins column 0 one pitch higher
    a, b, c, d = idx[:, :-1], nxt[:, :-1], nxt[:, 1:], idx[:, 1:]
    valid = np.ones_like(a, bool)
    valid[-1, -per_pitch - 1:] = False  # rolled seam indices past the top row
    quads = np.stack([a, b, c, d], axis=-1)[valid]
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    verts = np.vstack([side, [[0, 0, 0], [0, 0, length]]])
    bottom, top = len(side), len(side) + 1
    ring_lo = idx[:, 0]  # every column reaches z = 0 in its first row (and z = length in its last)
    ring_hi = idx[:, -1]
    k = np.roll(np.arange(columns), -1)
    caps = np.concatenate([np.column_stack([ring_lo[k], ring_lo, np.full(columns, bottom)]),
                           np.column_stack([ring_hi, ring_hi[k], np.full(columns, top)])])
    rod = prepare((verts, np.concatenate([faces, caps])), remesh=None)  # cleaned only: its grid follows the helix
    v = rod.to_input_units(rod.vertices).numpy()
    return mf.Manifold(mf.Mesh64(vert_properties=v, tri_verts=rod.faces.numpy().astype(np.uint32)))


def _hex_nut(af: float = 24 * MM, height: float = 13 * MM, bore: float = 8 * MM):
    """M16 hex nut: a hexagonal prism with a plain bore."""
    prism = mf.Manifold.cylinder(height, af / np.sqrt(3), circular_segments=6)
    hole = mf.Manifold.cylinder(3 * height, bore, circular_segments=48).translate([0, 0, -height])
    solid = (prism - hole).refine_to_length(2 * MM)

    def labels(p):
        ang = np.arctan2(p[:, 1], p[:, 0])
        sector = np.round((ang - np.pi / 6) / (np.pi / 3)) * (np.pi / 3) + np.pi / 6  # flat normal directions
        d = p[:, 0] * np.cos(sector) + p[:, 1] * np.sin(sector)
        return {"bore": np.flatnonzero(_near(_radius(p), bore)), "flats": np.flatnonzero(_near(d, af / 2))}

    return solid, labels


def _l_bracket(width: float = 80 * MM, depth: float = 60 * MM, height: float = 60 * MM, thick: float = 5 * MM,
               hole: float = 4 * MM):
    """L-bracket: a base plate and an upright flange, each with two mounting holes."""
    base = mf.Manifold.cube([width, depth, thick]).translate([-width / 2, 0, 0])
    flange = mf.Manifold.cube([width, thick, height]).translate([-width / 2, 0, 0])
    cutter = mf.Manifold.cylinder(4 * thick, hole, circular_segments=40).translate([0, 0, -thick])
    holes = [cutter.translate([x, depth * 0.6, 0]) for x in (-25 * MM, 25 * MM)]
    holes += [cutter.rotate([-90, 0, 0]).translate([x, -thick, height * 0.65]) for x in (-25 * MM, 25 * MM)]
    solid = mf.Manifold.batch_boolean([base + flange] + holes, mf.OpType.Subtract).refine_to_length(3 * MM)
    centres = [((x, depth * 0.6), (0, 1)) for x in (-25 * MM, 25 * MM)] + [((x, height * 0.65), (0, 2)) for x in (-25 * MM, 25 * MM)]

    def labels(p):
        on_hole = np.zeros(len(p), bool)
        for c, axes in centres:
            on_hole |= _near(_radius(p, c, axes), hole)
        return {"holes": np.flatnonzero(on_hole), "base": np.flatnonzero((p[:, 2] <= thick + 1e-6) & (p[:, 1] > thick)),
                "flange": np.flatnonzero(p[:, 1] <= thick + 1e-6)}

    return solid, labels


def _mug(radius: float = 36 * MM, height: float = 95 * MM, wall: float = 4 * MM, bottom: float = 6 * MM,
         handle_r: float = 24 * MM, handle_t: float = 6 * MM):
    """Mug: a cylindrical cup with a toroidal handle."""
    outer = mf.Manifold.cylinder(height, radius, circular_segments=72)
    cavity = mf.Manifold.cylinder(height, radius - wall, circular_segments=72).translate([0, 0, bottom])
    torus = mf.CrossSection.circle(handle_t, 24).translate([handle_r, 0]).revolve(48)
    handle = torus.rotate([90, 0, 0]).translate([radius + handle_r * 0.35, 0, height * 0.5])
    solid = ((outer + handle) - cavity).refine_to_length(4 * MM)

    def labels(p):
        r, z = _radius(p), p[:, 2]
        return {"wall": np.flatnonzero(_near(r, radius) & (z > 1e-6) & (z < height - 1e-6)),
                "inner_wall": np.flatnonzero(_near(r, radius - wall) & (z > bottom + 1e-6)),
                "bottom": np.flatnonzero(_near(z, 0.0)), "inner_bottom": np.flatnonzero(_near(z, bottom) & (r < radius - wall)),
                "rim": np.flatnonzero(_near(z, height)),
                "handle": np.flatnonzero(r > radius + 0.1 * MM)}

    return solid, labels


def _plate(radius: float = 70 * MM, foot: float = 51 * MM, height: float = 30 * MM, thick: float = 4 * MM,
           lip: float = 5 * MM):
    """Deep plate: a flat well, a steep side of constant thickness and a flat lip on top, revolved.

    The side is steep enough (58 degrees) that the Franka hand can pinch it, one finger in the well.
    """
    slope = (radius - foot) / height  # run per rise of the side
    inner_foot = radius - lip - (height - thick) * slope
    profile = np.array([(0, 0), (foot, 0), (radius, height), (radius - lip, height), (inner_foot, thick), (0, thick)])
    solid = mf.CrossSection([profile]).revolve(96).refine_to_length(6 * MM)

    def labels(p):
        r, z = _radius(p), p[:, 2]
        base, well, rim = _near(z, 0.0), _near(z, thick) & (r < inner_foot), _near(z, height)
        return {"base": np.flatnonzero(base), "well": np.flatnonzero(well), "rim": np.flatnonzero(rim),
                "side": np.flatnonzero(~(base | well | rim))}

    return solid, labels


BUILTINS = {b.name: b for b in (
    Builtin("spur_gear", "gear", _spur_gear, "spur gear, 18 involute teeth, module 3 mm, 15 mm wide, 12 mm bore", remesh=1.0 * MM),
    Builtin("hex_screw", "fastener", _hex_screw, "M12 x 50 hex-head screw with a helical thread",
            freeform=("thread",)),
    Builtin("hex_nut", "fastener", _hex_nut, "M16 hex nut, 24 mm across flats"),
    Builtin("l_bracket", "bracket", _l_bracket, "L-bracket 80 x 60 x 60 mm, 5 mm plate, four 8 mm holes", remesh=2 * MM),
    Builtin("mug", "container", _mug, "mug, 72 mm diameter, 95 mm tall, 4 mm wall, with handle"),
    Builtin("plate", "container", _plate, "deep plate, 140 mm diameter, 30 mm deep, steep side, flat lip"),
)}


def builtin_names() -> list[str]:
    return list(BUILTINS)


def load_builtin(name: str) -> Mesh:
    """The prepared built-in object `name` (a fresh copy; generated once per process)."""
    if name not in BUILTINS:
        raise SlipdiffError(f"no built-in object {name!r}; choose one of {', '.join(BUILTINS)}")
    return copy.deepcopy(_generate(name))


@lru_cache(maxsize=None)
def _generate(name: str) -> Mesh:
    """The built-in `name`, kept on disk (`cache.cached`) by its name, the code that makes it (this
    module and `mesh`), the versions of the libraries that mesh it and the vector code numpy runs
    (its AVX-512 sorts make other remeshed meshes: docs/method.md): the remeshed ones take 2-3 s."""
    versions = repr([metadata.version(p) for p in ("manifold3d", "pymeshlab", "trimesh", "numpy")]).encode()
    key = name.encode() + versions + numpy_features() + code_digest(sys.modules[__name__], mesh_module)
    return cached("builtins", name, key, lambda: _build(name))


def _build(name: str) -> Mesh:
    spec = BUILTINS[name]
    solid, labels = spec.build()
    out = solid.to_mesh64()
    surface = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts, np.int64), process=False)
    # remeshed (or not) here, in metres, as each built-in is designed; the screw's grid follows its helix
    mesh = prepare(remesh(surface, spec.remesh) if spec.remesh else surface, name=name, remesh=None)
    mesh.units, mesh.category = "m", spec.category
    points = mesh.to_input_units(mesh.vertices).numpy()
    mesh.labels = {k: torch.from_numpy(v.astype(np.int64)) for k, v in labels(points).items()}
    mesh.freeform = spec.freeform
    return mesh


def load_object(source, **prepare_options) -> Mesh:
    """A built-in object by name, or any mesh file / trimesh / (V, F) prepared with `prepare_options`."""
    if isinstance(source, str) and source in BUILTINS:
        return load_builtin(source)
    return prepare(source, **prepare_options)
