"""Training-time augmentation: new shapes and their transferred episodes, drawn on the fly inside a
policy's DataLoader (as kornia and torchvision.transforms.v2 augment images).

- `SlippageAugment(source)`: a callable. Given a source episode (a LeRobot dataset of a source demo,
  as `slipdiff demo --out` writes it) it returns a new transferred episode on a newly drawn shape:
  the LeRobot frame keys of `slipdiff generate` (observation.state, action, observation.object_pose)
  plus observation.object_points (the variant's surface points in the object's pose at every frame,
  the same points through the correspondence), the parameters drawn and the pre-simulation verdict.
  Parameters come from one `torch.Generator` seeded by (seed, index), so `transform(index=i)` is the
  same episode for the same seed in any process; episodes whose checks fail are redrawn (at most
  `redraws` times, and counted in `redrawn`).
- `AugmentedEpisodes(transform, length)`: a map-style Dataset of such episodes.
- `AugmentedWindows(transform, horizon)`: an IterableDataset of behaviour-cloning windows (the
  observation at frame t, the action chunk t .. t + horizon - 1, padded past the end and flagged in
  `action_is_pad`). Each DataLoader worker keeps a pool of augmented episodes and replaces one with a
  freshly drawn one every `refresh` windows, so one episode (about 0.2 s to make) serves hundreds of
  windows and the loader keeps ahead of training.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .augmenter import Augmenter
from .errors import SlipdiffError

WINDOW_KEYS = ("observation.state", "observation.object_pose", "observation.object_points")


def _mix(*numbers: int) -> int:
    """A 63-bit seed from a few integers (Python's hash of a tuple differs between processes)."""
    h = 1469598103934665603
    for n in numbers:
        h = ((h ^ (n & 0xFFFFFFFFFFFFFFFF)) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h & 0x7FFFFFFFFFFFFFFF


def _source_augmenter(source, mesh=None, category=None, **options) -> Augmenter:
    """An Augmenter for a LeRobot source-demo folder (its object from the metadata: a built-in's name,
    else `mesh`), or for an Augmenter, built-in name or mesh as it is."""
    from .lerobot_io import META_FILE, load_demo

    if isinstance(source, Augmenter):
        return source
    path = Path(source)
    if path.is_dir():
        meta_path = path / META_FILE
        if not meta_path.is_file():
            raise SlipdiffError(f"{path}: no {META_FILE}: not a source demo written by `slipdiff demo --out`")
        meta = json.loads(meta_path.read_text())
        if meta.get("kind", "source") != "source":
            raise SlipdiffError(f"{path}: a dataset of {meta['kind']} episodes; the transform takes a source demo "
                                "(`slipdiff demo NAME --out DIR`)")
        demo = load_demo(path)
        return Augmenter(mesh if mesh is not None else meta["name"], category, demo, **options)
    return Augmenter(source, category, **options)


class SlippageAugment:
    """New transferred episodes on newly drawn shapes of one object (see the module's notes).

    source: a source-demo dataset folder, an `Augmenter`, a built-in name or a mesh file (with
    category); options go to `Augmenter` (reach, ranges, points, iterations, stage2, device, ...). With
    device="cuda" inside DataLoader workers, give the loader multiprocessing_context="spawn" (CUDA does
    not start in forked processes).
    """

    def __init__(self, source, *, mesh=None, category=None, seed: int = 0, redraws: int = 8, batch: int = 1, **options):
        self.augmenter = _source_augmenter(source, mesh, category, **options)
        self.seed, self.redraws, self.batch = seed, redraws, batch
        self.redrawn = 0  # episodes drawn again because their pre-simulation checks failed

    def generator(self, index: int, stream: int = 0) -> torch.Generator:
        """The generator of draw `index` (stream 1: the window sampler's), the same in every process."""
        return torch.Generator().manual_seed(_mix(self.seed, stream, index))

    def __call__(self, episode: dict | None = None, *, index: int = 0) -> dict:
        """A new episode for draw `index` (the source episode, when given, must be this object's)."""
        if episode is not None and "observation.state" in episode:
            steps = len(episode["observation.state"])
            if steps != self.augmenter.demo.steps:
                raise SlipdiffError(f"the source episode has {steps} frames, the augmenter's demo {self.augmenter.demo.steps}")
        return self.many(1, index=index)[0]

    def many(self, count: int, *, index: int = 0) -> list[dict]:
        """`count` episodes from draw `index` on, solved together (shapes of one family share a solve)."""
        g = self.generator(index)
        out: list[dict] = []
        for attempt in range(self.redraws + 1):
            drawn = self.augmenter.episodes(self.augmenter.get_params(g, count - len(out)))
            good = [e for e in drawn if e["verdict"]["ok"]]
            self.redrawn += len(drawn) - len(good)
            out += good
            if len(out) == count:
                return out
        raise SlipdiffError(f"{self.augmenter.mesh.name}: {self.redraws + 1} draws gave only {len(out)} of {count} episodes "
                            "that pass the pre-simulation checks; narrow the parameter ranges")


class AugmentedEpisodes(torch.utils.data.Dataset):
    """`length` augmented episodes; item i is `transform(index=i)` (the same for the same seed)."""

    def __init__(self, transform: SlippageAugment, length: int):
        self.transform, self.length = transform, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.length:
            raise IndexError(i)
        return self.transform(index=i)


def window(episode: dict, t: int, horizon: int) -> dict:
    """The observation at frame t and the action chunk t .. t + horizon - 1 (the last action repeated
    past the end, flagged in action_is_pad), as LeRobot's delta_timestamps gives them."""
    actions = episode["action"]
    steps = torch.arange(t, t + horizon)
    pad = steps >= len(actions)
    return {**{k: episode[k][t] for k in WINDOW_KEYS}, "action": actions[steps.clamp_max(len(actions) - 1)],
            "action_is_pad": pad, "frame_index": torch.tensor(t)}


class AugmentedWindows(torch.utils.data.IterableDataset):
    """Behaviour-cloning windows from a pool of augmented episodes that each worker keeps refreshing.

    pool: episodes a worker holds; refresh: windows served between two new episodes; windows: how many
    windows one pass yields per worker (None: without end). Worker w draws episodes with indices
    w, w + workers, ... of the transform, so a run is reproducible for a given seed and worker count.
    """

    def __init__(self, transform: SlippageAugment, horizon: int = 10, *, pool: int = 8, refresh: int = 64,
                 windows: int | None = None):
        self.transform, self.horizon, self.pool, self.refresh, self.windows = transform, horizon, pool, refresh, windows

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        draws = iter(range(worker, 1 << 62, workers))
        pool = self.transform.many(self.pool, index=next(draws) * self.pool)
        g = self.transform.generator(worker, stream=1)
        served = 0
        while self.windows is None or served < self.windows:
            if served and served % self.refresh == 0:
                k = int(torch.randint(len(pool), (1,), generator=g))
                pool[k] = self.transform.many(1, index=next(draws) * self.pool)[0]
            episode = pool[int(torch.randint(len(pool), (1,), generator=g))]
            t = int(torch.randint(len(episode["action"]), (1,), generator=g))
            yield window(episode, t, self.horizon)
            served += 1
