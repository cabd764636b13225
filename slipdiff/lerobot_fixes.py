"""What slipdiff changes in lerobot 0.4.4 at run time, and why (`apply`, called by
`lerobot_io.import_lerobot`).

lerobot 0.4.4 is the last release for Python 3.11, so faults fixed upstream after it are mended here,
each by replacing one lerobot name with a wrapper that keeps lerobot's behaviour elsewhere:
- image statistics (`ImageStats`): lerobot squares uint8 pixels in uint8, so every camera's `std` in
  `meta/stats.json` came out about 1000 times too small (lerobot issue #3682, fixed by PR #3697);
- its per-row image-embedding pass, which returns tables without images unchanged (skipped for them);
- the costs of saving an episode that buy nothing here: a task's index looked up once per frame
  (remembered), each episode table's contents hashed for a `datasets` fingerprint (a random one),
  and its array columns converted to Arrow frame by frame (each at once);
- its process-wide video decoder cache, which a forked DataLoader worker shared (issue #2488);
- its log lines about the video backend, and FFmpeg's x264 statistics after every video;
- its streaming video encoder's way from a frame to PyAV: through a PIL image and back to bytes
  (`_frames_straight_to_pyav`);
- and one choice where lerobot 0.4.4 offers none: x264's preset (`x264_preset`; it passes a preset to
  SVT-AV1 only).
"""

from __future__ import annotations

import ctypes
import glob
import logging
import os
import threading
from pathlib import Path

import numba
import numpy as np


def apply() -> None:
    """Import lerobot's dataset modules with every fix installed (once; later calls change nothing)."""
    logging.getLogger().addFilter(_QUIET_VIDEO_BACKEND)  # before the import, which logs it
    import datasets

    datasets.disable_progress_bars()
    from lerobot.datasets import compute_stats, lerobot_dataset

    if not getattr(compute_stats.RunningQuantileStats, "exact_for_uint8", False):
        compute_stats.RunningQuantileStats = image_stats_class(compute_stats.RunningQuantileStats)
    embed = getattr(lerobot_dataset, "embed_images", None)
    if embed is not None and not getattr(embed, "skips_tables_without_images", False):
        lerobot_dataset.embed_images = _embed_where_needed(embed)
    metadata = lerobot_dataset.LeRobotDatasetMetadata
    if not getattr(metadata.get_task_index, "remembered", False):
        metadata.get_task_index = _remembered_task_indices(metadata.get_task_index)
    dataset = lerobot_dataset.LeRobotDataset
    if not getattr(dataset._save_episode_data, "unhashed", False):
        dataset._save_episode_data = _unhashed_episode_tables(dataset._save_episode_data)
    _fork_safe_video_decoders()
    _frames_straight_to_pyav()


def image_stats_class(running_stats: type) -> type:
    """`ImageStats`: lerobot's running statistics class `running_stats`, mended for integer data."""

    class ImageStats(running_stats):
        """lerobot's running statistics (mean, std, min, max, histogram quantiles), with integer batches
        promoted to float64 before they are squared (lerobot PR #3697), and uint8 batches (camera frames)
        counted by value, 256 bins a channel. lerobot's streaming video encoder feeds one frame at a time,
        and its 5000-bin histograms, re-binned whenever the range grows, cost 0.8 core-seconds for a
        camera's 300 frames; the value counts give the same figures (lerobot's histogram is filled from
        them when the statistics are asked for) for a fraction of that (`_value_counts`)."""

        exact_for_uint8 = True

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._value_counts = None  # (channels, 256) while only uint8 batches have come

        def update(self, batch: np.ndarray) -> None:
            batch = np.asarray(batch)
            if batch.dtype == np.uint8 and self._count == 0:
                flat = batch.reshape(-1, batch.shape[-1])
                channels = flat.shape[1]
                counts = _value_counts(flat)
                if self._value_counts is not None and self._value_counts.shape[0] != channels:
                    raise ValueError("The length of new vectors does not match the initialized vector length.")
                self._value_counts = counts if self._value_counts is None else self._value_counts + counts
                return
            self._fold_value_counts()
            if np.issubdtype(batch.dtype, np.integer) or batch.dtype == np.bool_:
                batch = batch.astype(np.float64)
            super().update(batch)

        def get_statistics(self) -> dict[str, np.ndarray]:
            self._fold_value_counts()
            return super().get_statistics()

        def _fold_value_counts(self) -> None:
            """Turn the value counts into lerobot's own state: moments, range and histograms over
            [min, max] as a first update with all those values would have made them."""
            counts, self._value_counts = self._value_counts, None
            if counts is None:
                return
            values = np.arange(256, dtype=np.float64)
            total = counts.sum(1).astype(np.float64)
            self._count = int(total[0])
            self._mean = counts @ values / total
            self._mean_of_squares = counts @ values**2 / total
            seen = counts > 0
            self._min = np.array([values[row].min() for row in seen])
            self._max = np.array([values[row].max() for row in seen])
            self._bin_edges = [np.linspace(lo - 1e-10, hi + 1e-10, self._num_quantile_bins + 1)
                               for lo, hi in zip(self._min, self._max)]
            self._histograms = []
            for row, edges in zip(counts, self._bin_edges):
                bins = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, self._num_quantile_bins - 1)
                self._histograms.append(np.bincount(bins, weights=row, minlength=self._num_quantile_bins).astype(np.float64))

    ImageStats.__qualname__ = ImageStats.__name__
    return ImageStats


def _value_counts(flat: np.ndarray) -> np.ndarray:
    """(channels, 256) int64: how often each value occurs in each column of the uint8 array (N, channels).

    A camera frame is mostly runs of one value (the table, the background), and a single table of
    counters makes each count of a run wait for the one before; four tables, a pixel to each in turn,
    do not: 0.045 against OpenCV's `calcHist` 0.088 CPU ms for a 128-pixel frame's three channels
    (NumPy's `bincount`: 0.16), and about 0.05 core-seconds less an episode of two cameras in the
    dataset writer (scratch measurements)."""
    counts = np.zeros((4, flat.shape[1], 256), np.int64)
    _count_values(np.ascontiguousarray(flat, dtype=np.uint8), counts)
    return counts.sum(0)


@numba.njit(cache=True, nogil=True)
def _count_values(flat, counts):
    """counts[i % 4, c, flat[i, c]] += 1 for every pixel i and channel c (see `_value_counts`)."""
    for i in range(flat.shape[0]):
        table = counts[i & 3]
        for c in range(flat.shape[1]):
            table[c, flat[i, c]] += 1


class _QuietVideoBackend(logging.Filter):
    """lerobot warns at import that torchcodec is missing and pyav decodes videos; that is the plan here."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "torchcodec" not in str(record.msg)


_QUIET_VIDEO_BACKEND = _QuietVideoBackend()  # one filter, however often `apply` runs


def quiet_encoder() -> None:
    """FFmpeg's own log threshold at errors: lerobot's encoder hands logging back to FFmpeg's default
    callback after each video, which would print x264's statistics (about 25 lines a video) at INFO.
    PyAV does not expose av_log_set_level, so it is called in the libavutil that PyAV loaded."""
    import av

    for lib in glob.glob(str(Path(av.__file__).resolve().parents[1] / "av.libs" / "libavutil*.so*")):
        ctypes.CDLL(lib).av_log_set_level(av.logging.ERROR)


def x264_preset(preset: str) -> None:
    """H.264 videos encoded at x264's `preset` where lerobot names none (it names one for SVT-AV1
    only, so x264 ran at its default, "medium"), for every video lerobot encodes in this process."""
    from lerobot.datasets import video_utils

    options = getattr(video_utils._get_codec_options, "original", video_utils._get_codec_options)

    def codec_options(vcodec, *args, **kwargs):
        chosen = options(vcodec, *args, **kwargs)
        if vcodec in ("h264", "libx264"):
            chosen.setdefault("preset", preset)
        return chosen

    codec_options.original = options
    video_utils._get_codec_options = codec_options


def _fork_safe_video_decoders() -> None:
    """lerobot 0.4.4 keeps one video decoder per file in a process-wide cache, with the file handle it
    reads. A DataLoader worker forked after the main process read a frame inherits both, and the two
    processes then move one file offset: "Could not push packet to decoder: Invalid data found" (lerobot
    issue #2488; PR #4526 proposes the same fix). Here a forked child forgets the decoders it inherited
    and opens its own. Plain lerobot, without slipdiff imported, still has the fault (the README says
    how to avoid it there)."""
    from lerobot.datasets import video_utils

    cache = getattr(video_utils, "_default_decoder_cache", None)
    if cache is None or getattr(cache, "forgotten_at_fork", False):
        return

    def forget():
        cache._lock = threading.Lock()  # a lock some thread held at the fork would stay held in the child
        cache._cache = {}

    os.register_at_fork(after_in_child=forget)
    cache.forgotten_at_fork = True


class _ArrayFrame:
    """A camera frame (H, W, 3) uint8 where lerobot's encoder makes a PIL image of it."""

    def __init__(self, array: np.ndarray):
        self.array = array


def _frames_straight_to_pyav() -> None:
    """lerobot's streaming encoder thread turns each frame into a PIL image (`Image.fromarray`) and that
    into a PyAV frame (`av.VideoFrame.from_image`, which copies the image's bytes out again). Here the
    names it calls in lerobot's `video_utils` hand an RGB uint8 array straight to PyAV's
    `VideoFrame.from_ndarray` instead: the same frame, bit for bit, for 0.12 against 0.17 CPU ms a
    128-pixel frame. Anything else (lerobot's PNG path opens real images) goes to PIL and PyAV as before."""
    import av
    from lerobot.datasets import video_utils
    from PIL import Image

    if getattr(video_utils.Image, "passes_arrays", False):
        return

    def fromarray(array, *args, **kwargs):
        rgb = (not args and not kwargs and isinstance(array, np.ndarray) and array.dtype == np.uint8
               and array.ndim == 3 and array.shape[2] == 3)
        return _ArrayFrame(array) if rgb else Image.fromarray(array, *args, **kwargs)

    def from_image(image):
        if isinstance(image, _ArrayFrame):
            return av.VideoFrame.from_ndarray(image.array, format="rgb24")
        return av.VideoFrame.from_image(image)

    video_utils.av = _Module(av, VideoFrame=_Module(av.VideoFrame, from_image=from_image))
    video_utils.Image = _Module(Image, fromarray=fromarray, passes_arrays=True)


class _Module:
    """A module as seen through a few replaced names: `names` first, the module's own otherwise."""

    def __init__(self, module, **names):
        self._module, self._names = module, names

    def __getattr__(self, name):
        return self._names[name] if name in self._names else getattr(self._module, name)


def _embed_where_needed(embed):
    """lerobot's `embed_images`, skipped for an episode table that has no image (or other embedded)
    feature: lerobot 0.4.4 runs it row by row on every episode, where it returns the table unchanged
    (1.2 s of the 2.7 s it takes to save a 300-frame episode whose cameras are videos)."""
    from datasets.features.features import require_storage_embed

    def embed_images(dataset):
        if not any(require_storage_embed(feature) for feature in dataset.features.values()):
            return dataset
        return embed(dataset)

    embed_images.skips_tables_without_images, embed_images.original = True, embed
    return embed_images


def _remembered_task_indices(get_task_index):
    """lerobot's `get_task_index`, remembered per task table: lerobot 0.4.4 looks an episode's task up
    once per frame when it saves the episode (300 pandas lookups, about 0.04 core-seconds), and a task
    keeps its index once the table has it (lerobot only appends tasks)."""

    def remembered(self, task: str) -> int | None:
        memo = self.__dict__.get("_remembered_task_indices")
        if memo is None or memo[0] is not self.tasks:  # a table read again starts afresh
            memo = self._remembered_task_indices = (self.tasks, {})
        if task not in memo[1]:
            index = get_task_index(self, task)
            if index is None:  # not in the table yet
                return None
            memo[1][task] = index
        return memo[1][task]

    remembered.remembered, remembered.original = True, get_task_index
    return remembered


_UNHASHED = threading.local()  # set while lerobot saves an episode's table in this thread


def _unhashed_episode_tables(save_episode_data):
    """lerobot's `_save_episode_data`, whose episode table gets a random `datasets` fingerprint, as
    `datasets` gives a table it cannot hash, instead of one hashed from its contents (about 0.04
    core-seconds a 300-frame episode): the fingerprint names cached transforms of the table, and this
    one is written to parquet and dropped. Only the thread saving an episode is affected. Its array
    columns come to `datasets` as Arrow arrays already (`_arrow_columns`)."""
    from datasets import arrow_dataset, fingerprint

    hashed = getattr(arrow_dataset.generate_fingerprint, "original", arrow_dataset.generate_fingerprint)

    def generate_fingerprint(dataset) -> str:
        return fingerprint.generate_random_fingerprint() if getattr(_UNHASHED, "saving", False) else hashed(dataset)

    generate_fingerprint.original = hashed
    arrow_dataset.generate_fingerprint = generate_fingerprint

    def save(self, episode_buffer, *args, **kwargs):
        _UNHASHED.saving = True
        try:
            return save_episode_data(self, _arrow_columns(episode_buffer, self.hf_features), *args, **kwargs)
        finally:
            _UNHASHED.saving = False

    save.unhashed, save.original = True, save_episode_data
    return save


def _arrow_columns(buffer: dict, features) -> dict:
    """`buffer` with each numeric (T, ...) array of a `datasets` list-of-values or Array2D-5D feature
    made an Arrow array in one conversion of the whole array: `datasets` converts such a column frame
    by frame otherwise (about 0.03 core-seconds a 300-frame episode with 256 object points). The table
    it makes of them is the same."""
    import pyarrow as pa
    from datasets.features import features as hf

    out = dict(buffer)
    for key, feature in features.items():
        value = buffer.get(key)
        if not (isinstance(value, np.ndarray) and value.ndim >= 2 and value.dtype.kind in "fiu"):
            continue
        if isinstance(feature, (hf.Array2D, hf.Array3D, hf.Array4D, hf.Array5D)):
            out[key] = pa.ExtensionArray.from_storage(feature(), hf.numpy_to_pyarrow_listarray(value))
        elif isinstance(feature, hf.List) and isinstance(feature.feature, hf.Value):
            out[key] = hf.numpy_to_pyarrow_listarray(value)
    return out
