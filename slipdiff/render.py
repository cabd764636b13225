"""Pictures of meshes: shaded triangles coloured per face, one panel per mesh (matplotlib, headless)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from .atomic import write_atomic  # noqa: E402

KIND_COLOURS = {"plane": "#4c72b0", "cylinder": "#dd8452", "sphere": "#55a868", "other": "#b0b0b0"}
# A panel is about 350 pixels wide: more triangles than this draw no differently, only slower
# (matplotlib draws a path per triangle: a 20k-face mug's 25 panels took 6 s, 4000 faces each 1.5 s).
PICTURE_FACES = 4000


def draw(ax, vertices: np.ndarray, faces: np.ndarray, colours, title: str = "", view=(25, -60), limits=None) -> None:
    """Draw one shaded mesh on a 3D axis; colours is one colour or one per face; limits (lo, hi) fix the box."""
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    base = np.broadcast_to(np.asarray(matplotlib.colors.to_rgba_array(colours))[:, :3], (len(faces), 3))
    light = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])
    shade = 0.45 + 0.55 * np.abs(normals @ light)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=base * shade[:, None], edgecolors="none"))
    lo, hi = limits if limits is not None else (vertices.min(axis=0), vertices.max(axis=0))
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(*view)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)


def save_panels(panels: list[dict], path, columns: int = 4, legend: dict | None = None, title: str = "") -> Path:
    """Write a grid of mesh panels (dicts with vertices, faces, colours, title) to a PNG, atomically.

    All panels share one box, so sizes compare across panels (a wider variant looks wider).
    """
    limits = (np.min([p["vertices"].min(axis=0) for p in panels], axis=0), np.max([p["vertices"].max(axis=0) for p in panels], axis=0))
    rows = int(np.ceil(len(panels) / columns))
    cols = min(columns, len(panels))
    fig = plt.figure(figsize=(max(3.2 * cols, 4.8), 3.2 * rows + 0.4 * bool(title) + 0.3 * bool(legend)))
    for i, panel in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        draw(ax, panel["vertices"], panel["faces"], panel["colours"], panel.get("title", ""), limits=limits)
    if legend:
        handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in legend.values()]
        fig.legend(handles, list(legend), loc="lower center", ncol=len(legend), frameon=False, fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _save(fig, path) -> Path:
    try:
        return write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


def regions_picture(mesh, regions, path, title: str | None = None) -> Path:
    """A picture of `mesh` with every face coloured by the kind of its slippable region."""
    from .regions import KINDS, face_kinds

    colours = np.array([KIND_COLOURS[k] for k in KINDS])[face_kinds(mesh, regions)]
    counts = {k: sum(r.kind == k for r in regions) for k in KINDS}
    panel = {"vertices": mesh.vertices.numpy(), "faces": mesh.faces.numpy(), "colours": colours,
             "title": title or f"{mesh.name}: " + ", ".join(f"{n} {k}" for k, n in counts.items() if n)}
    return save_panels([panel], path, columns=1, legend=KIND_COLOURS)


def filmstrip(rows: list[tuple[str, np.ndarray]], path, titles: list[str] | None = None) -> Path:
    """A grid of rendered frames: one row per (label, frames (K, H, W, 3)) pair, K frames each."""
    cols = max(len(frames) for _, frames in rows)
    fig, axes = plt.subplots(len(rows), cols, figsize=(2.2 * cols, 2.3 * len(rows)), squeeze=False)
    for r, (label, frames) in enumerate(rows):
        for c in range(cols):
            ax = axes[r, c]
            ax.set_axis_off()
            if c < len(frames):
                ax.imshow(frames[c])
            if titles and r == 0 and c < len(titles):
                ax.set_title(titles[c], fontsize=9)
        axes[r, 0].text(-0.05, 0.5, textwrap.fill(label, 18, replace_whitespace=False), transform=axes[r, 0].transAxes,
                        ha="right", va="center", fontsize=8)
    fig.subplots_adjust(left=0.2, wspace=0.03, hspace=0.08)
    return _save(fig, path)


def bar_chart(values: dict, spread: dict, path, title: str = "", ylabel: str = "success rate") -> Path:
    """Bars of values {label: rate in [0, 1]} with error bars of `spread` (same labels)."""
    labels = list(values)
    fig, ax = plt.subplots(figsize=(1.6 * len(labels) + 1.5, 3.2))
    ax.bar(labels, [100 * values[k] for k in labels], yerr=[100 * spread.get(k, 0.0) for k in labels], capsize=4,
           color="#4c72b0")
    ax.set_ylim(0, 100)
    ax.set_ylabel(f"{ylabel} (%)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)
