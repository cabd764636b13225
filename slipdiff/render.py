"""Pictures of meshes: shaded triangles coloured per face, one panel per mesh (headless).

A panel is drawn by the painter's algorithm: the triangles projected orthographically in the panel's
view, farthest first, each filled with its colour shaded by its normal (Pillow, at SUPERSAMPLE times the
panel's size, then scaled down: smooth edges), and the panels are put together with their titles in
Pillow too. matplotlib's 3D axes did the same a path object a triangle: the 25 panels of a built-in's
variants took about 3.4 core-seconds, in every object of every run (docs/benchmarks.md, stop 43).
Pillow draws the filmstrips of rendered frames too; matplotlib draws the charts.
"""

from __future__ import annotations

import functools
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from .atomic import write_atomic  # noqa: E402

KIND_COLOURS = {"plane": "#4c72b0", "cylinder": "#dd8452", "sphere": "#55a868", "other": "#b0b0b0"}
# A panel is PANEL_PIXELS wide: more triangles than this draw no differently, only slower
PICTURE_FACES = 4000
PANEL_PIXELS, SUPERSAMPLE, TITLE_PIXELS, LEGEND_PIXELS = 320, 2, 26, 110
# A filmstrip's frames are shown this wide, this far apart, after a label column of this width
FRAME_PIXELS, FRAME_GAP, LABEL_PIXELS, LABEL_CHARACTERS = 192, 6, 170, 22
VIEW = (25.0, -60.0)  # elevation and azimuth in degrees (matplotlib's convention): from the front left, above
LIGHT = np.array([0.4, -0.5, 0.75]) / np.linalg.norm([0.4, -0.5, 0.75])


def view_axes(view=VIEW) -> np.ndarray:
    """(3, 3): the picture's right, up and towards-the-viewer directions in the mesh's frame (z up)."""
    elevation, azimuth = np.radians(view)
    towards = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    right = np.array([-np.sin(azimuth), np.cos(azimuth), 0.0])
    return np.stack([right, np.cross(towards, right), towards])


def mesh_image(vertices: np.ndarray, faces: np.ndarray, colours, limits=None, view=VIEW,
               pixels: int = PANEL_PIXELS) -> np.ndarray:
    """(pixels, pixels, 3) uint8: the mesh on white, seen from `view`; colours is one colour or one per
    face; limits (lo, hi), a box that fills the picture (default: the mesh's own), so that pictures of
    one box share a scale."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces)
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    base = np.broadcast_to(np.asarray(matplotlib.colors.to_rgba_array(colours))[:, :3], (len(faces), 3))
    fill = np.round(255 * base * (0.45 + 0.55 * np.abs(normals @ LIGHT))[:, None]).astype(np.uint8)
    lo, hi = limits if limits is not None else (vertices.min(axis=0), vertices.max(axis=0))
    axes = view_axes(view)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T @ axes[:2].T
    middle, extent = (corners.min(0) + corners.max(0)) / 2, (corners.max(0) - corners.min(0)).max()
    size = pixels * SUPERSAMPLE
    scale = 0.92 * size / max(extent, 1e-12)
    screen = (tri @ axes[:2].T - middle) * [scale, -scale] + size / 2  # image rows grow downwards
    order = np.argsort((tri @ axes[2]).mean(axis=1))  # the farthest first
    image = Image.new("RGB", (size, size), "white")
    draw = ImageDraw.Draw(image)
    for corners_xy, colour in zip(screen[order].reshape(-1, 6).tolist(), map(tuple, fill[order].tolist())):
        draw.polygon(corners_xy, fill=colour)
    return np.asarray(image.resize((pixels, pixels), Image.LANCZOS))


def save_panels(panels: list[dict], path, columns: int = 4, legend: dict | None = None, title: str = "") -> Path:
    """Write a grid of mesh panels (dicts with vertices, faces, colours, title) to a PNG, atomically.

    All panels share one box, so sizes compare across panels (a wider variant looks wider). Each panel
    stands under its title; the picture's title goes above them all, the legend ({label: colour})
    below.
    """
    limits = (np.min([p["vertices"].min(axis=0) for p in panels], axis=0), np.max([p["vertices"].max(axis=0) for p in panels], axis=0))
    rows = int(np.ceil(len(panels) / columns))
    cols = min(columns, len(panels))
    cell, band = PANEL_PIXELS, TITLE_PIXELS
    above, below = 2 * band * bool(title), band * bool(legend)
    image = Image.new("RGB", (max(cols * cell, 2 * cell), above + rows * (cell + band) + below), "white")
    draw = ImageDraw.Draw(image)
    small, large = _font(13), _font(17)
    if title:
        draw.text((image.width / 2, band), title, fill="black", font=large, anchor="mm")
    margin = (image.width - cols * cell) // 2  # the panels in the middle
    for i, panel in enumerate(panels):
        r, c = divmod(i, cols)
        left, top = margin + c * cell, above + r * (cell + band)
        draw.text((left + cell / 2, top + band * 0.6), panel.get("title", ""), fill="black", font=small, anchor="mm")
        picture = mesh_image(panel["vertices"], panel["faces"], panel["colours"], limits)
        image.paste(Image.fromarray(picture), (left, top + band))
    if legend:  # a swatch and its label every LEGEND_PIXELS, centred
        x, y = (image.width - LEGEND_PIXELS * len(legend)) / 2, image.height - band / 2
        for label, colour in legend.items():
            draw.rectangle((x, y - 6, x + 12, y + 6), fill=colour)
            draw.text((x + 18, y), label, fill="black", font=small, anchor="lm")
            x += LEGEND_PIXELS
    return write_atomic(path, lambda tmp: image.save(tmp, format="png"))


@functools.cache
def _font(pixels: int):
    """matplotlib's own sans-serif typeface at `pixels` (it ships with matplotlib)."""
    from matplotlib import font_manager
    from PIL import ImageFont

    return ImageFont.truetype(font_manager.findfont(font_manager.FontProperties(family=["sans-serif"])), pixels)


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
    """A grid of rendered frames, written atomically: one row per (label, frames (K, H, W, 3)) pair,
    its label on the left, K frames each, shown FRAME_PIXELS wide, `titles` above the columns.
    Drawn in Pillow: matplotlib's axes took about 1.5 core-seconds for a built-in's six rows."""
    cols = max(len(frames) for _, frames in rows)
    cell, gap, band = FRAME_PIXELS, FRAME_GAP, TITLE_PIXELS
    left = LABEL_PIXELS + gap
    top = band if titles else gap
    image = Image.new("RGB", (left + cols * (cell + gap), top + len(rows) * (cell + gap)), "white")
    draw = ImageDraw.Draw(image)
    font = _font(13)
    for c, title in enumerate((titles or [])[:cols]):
        draw.text((left + c * (cell + gap) + cell / 2, band / 2), title, fill="black", font=font, anchor="mm")
    for r, (label, frames) in enumerate(rows):
        y = top + r * (cell + gap)
        text = "\n".join(textwrap.fill(line, LABEL_CHARACTERS) for line in label.split("\n"))
        draw.multiline_text((LABEL_PIXELS, y + cell / 2), text, fill="black", font=font, anchor="rm", align="right")
        for c, frame in enumerate(frames):
            shown = Image.fromarray(np.ascontiguousarray(frame, np.uint8)).resize((cell, cell), Image.BILINEAR)
            image.paste(shown, (left + c * (cell + gap), y))
    return write_atomic(path, lambda tmp: image.save(tmp, format="png"))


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
