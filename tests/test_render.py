"""The mesh pictures: the painter's algorithm draws the nearest triangle on top, a shared box keeps
sizes comparable, and a grid of panels comes out as one PNG."""

import numpy as np
from PIL import Image

from slipdiff.render import PANEL_PIXELS, TITLE_PIXELS, mesh_image, save_panels, view_axes


def _square(centre: np.ndarray, right: np.ndarray, up: np.ndarray, half: float):
    corners = np.array([centre + half * (sx * right + sy * up) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return corners, np.array([[0, 1, 2], [0, 2, 3]])


def test_the_nearer_of_two_overlapping_squares_is_drawn_on_top():
    right, up, towards = view_axes()
    near, near_faces = _square(0.5 * towards, right, up, 0.5)
    far, far_faces = _square(-0.5 * towards + 0.2 * right, right, up, 0.5)
    vertices = np.concatenate([far, near])  # the far square first in the input
    faces = np.concatenate([far_faces, near_faces + 4])
    colours = ["#ff0000"] * 2 + ["#0000ff"] * 2
    image = mesh_image(vertices, faces, colours).astype(int)
    middle = image[PANEL_PIXELS // 2, PANEL_PIXELS // 2]
    assert middle[2] > 100 and middle[0] < 30  # blue (shaded), where both squares are
    red = (image[..., 0] > 100) & (image[..., 2] < 30)
    assert red.any()  # the far square shows where the near one does not cover it
    assert red[:, : PANEL_PIXELS // 2].sum() == 0  # ... on its own side only


def test_a_shared_box_keeps_sizes_comparable():
    right, up, _ = view_axes()
    vertices, faces = _square(np.zeros(3), right, up, 0.5)
    own = (mesh_image(vertices, faces, "#4c72b0") < 250).any(-1).mean()
    lo, hi = vertices.min(0), vertices.max(0)
    shared = (mesh_image(vertices, faces, "#4c72b0", limits=(2 * lo, 2 * hi)) < 250).any(-1).mean()
    assert 0.2 < shared / own < 0.3  # half as wide and high in a box twice as large


def test_panels_make_one_picture_with_a_panel_in_every_cell(tmp_path):
    right, up, _ = view_axes()
    vertices, faces = _square(np.zeros(3), right, up, 0.5)
    panels = [{"vertices": vertices * (1 + k / 10), "faces": faces, "colours": "#4c72b0", "title": f"v{k}"} for k in range(5)]
    path = save_panels(panels, tmp_path / "p.png", columns=3, title="squares", legend={"plane": "#4c72b0"})
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (2 * TITLE_PIXELS + 2 * (PANEL_PIXELS + TITLE_PIXELS) + TITLE_PIXELS, 3 * PANEL_PIXELS, 3)
    top = 2 * TITLE_PIXELS + TITLE_PIXELS  # the picture's title, then each row's titles above its panels
    cells = [image[top + r * (PANEL_PIXELS + TITLE_PIXELS):][:PANEL_PIXELS, c * PANEL_PIXELS:(c + 1) * PANEL_PIXELS].astype(int)
             for r in range(2) for c in range(3)]
    blue = [(cell[..., 2] - cell[..., 0] > 30).mean() for cell in cells]
    assert all(b > 0.05 for b in blue[:5]) and blue[5] == 0  # five panels, the sixth cell empty
    assert blue[4] > blue[0]  # the larger squares look larger
    assert not list(tmp_path.glob(".*"))  # written atomically: no temporary file left


def test_a_filmstrip_shows_every_frame_in_its_cell_under_its_column_title(tmp_path):
    from slipdiff.render import FRAME_GAP, FRAME_PIXELS, LABEL_PIXELS, filmstrip

    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200)]
    rows = [(f"row {r}\n(front)", np.stack([np.full((16, 16, 3), colours[(r + c) % 3], np.uint8) for c in range(3 - r)]))
            for r in range(2)]
    path = filmstrip(rows, tmp_path / "f.png", titles=["a", "b", "c"])
    image = np.asarray(Image.open(path).convert("RGB")).astype(int)
    step = FRAME_PIXELS + FRAME_GAP
    assert image.shape == (TITLE_PIXELS + 2 * step, LABEL_PIXELS + FRAME_GAP + 3 * step, 3)
    for r, (_, frames) in enumerate(rows):
        for c in range(3):
            y, x = TITLE_PIXELS + r * step + FRAME_PIXELS // 2, LABEL_PIXELS + FRAME_GAP + c * step + FRAME_PIXELS // 2
            expected = colours[(r + c) % 3] if c < len(frames) else (255, 255, 255)  # the second row has two frames
            assert np.abs(image[y, x] - expected).max() <= 1, (r, c)
    labels, titles = image[TITLE_PIXELS:, :LABEL_PIXELS], image[:TITLE_PIXELS, LABEL_PIXELS:]
    assert (labels < 128).any() and (titles < 128).any()  # the labels and the titles are written
    assert not list(tmp_path.glob(".*"))  # written atomically: no temporary file left
