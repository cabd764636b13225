"""What writing an episode costs in lerobot's writer as the dataset grows: lerobot's own way (each
episode's video appended to the camera's latest file, up to its limit, 200 MB), the same at 2 MB (slipdiff's
way before stop 44), and slipdiff's (`lerobot_io`: a file an episode while writing, gathered into files of
up to `lerobot_io.VIDEO_FILE_MB` when the dataset is finished, `slipdiff.video_files`); and what x264
spends on a camera's frames at its default preset and at slipdiff's (`lerobot_io.VIDEO_PRESET`). One
run, the baselines beside.

lerobot appends an episode's video by copying the camera's whole latest file, so an episode costs more
to write the more episodes that file holds; a file an episode left as it is ("file_per_episode") costs
the reader instead: lerobot's decoder keeps every file it has read open. Episodes: the mug's rollouts of 4 variants, cameras at
128 px, repeated. Writer figures are core-seconds an episode (CPU time of all threads), for each block
of --block episodes of --episodes, and the core-seconds of finishing the dataset (lerobot's finalize,
and slipdiff's gathering where it runs). Reading: a fresh process takes each episode's first frame
through `LeRobotDataset` (both cameras decoded): the files it holds open after, its peak resident memory
and the wall seconds a frame.
The presets: one camera's 300 frames of each episode encoded as lerobot's encoder thread does it
(PIL image, PyAV frame, lerobot's codec options, one thread), CPU milliseconds a frame, the best of
--rounds alternating rounds, and the video's size.
Last line: one JSON object.
Run: python benchmarks/dataset_writer.py [--episodes 150] [--block 25] [--rounds 3]
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from episode_cost import cpu_seconds, episode_of

from slipdiff import lerobot_io
from slipdiff.correspondence import points_in_world
from slipdiff.pipeline import Config, Source, prepare_object
from slipdiff.sim.validate import run_job
from slipdiff.video_files import gather_videos


def rollout_episodes(count: int) -> list[dict]:
    """Episodes of `count` mug variants, as the main job writes them."""
    with tempfile.TemporaryDirectory() as tmp:
        prepared = prepare_object(Source("mug"), Path(tmp), Config([{"name": "mug"}], variants=count))
    episodes = []
    for b, _, job, points, _ in prepared.todo:
        _, rollout = run_job(job)
        if b > 0 and rollout is not None:
            episodes.append(episode_of(job, points_in_world(points, prepared.faces, prepared.samples,
                                                            rollout.object_poses), rollout))
    return episodes


def block_costs(episodes: list[dict], total: int, block: int, writing_mb: float, gather: bool, preset: str) -> dict:
    """Write `total` episodes with video files of at most `writing_mb` while writing, gathered when
    finished or not: core-seconds an episode for each block of `block`, of finishing, the files and MB."""
    lerobot_io.WRITING_VIDEO_FILE_MB, lerobot_io.VIDEO_PRESET = writing_mb, preset
    lerobot_io.gather_videos = gather_videos if gather else (lambda root, file_mb: None)
    costs = []
    with tempfile.TemporaryDirectory() as tmp:
        writer = lerobot_io.EpisodeWriter(Path(tmp) / "dataset", fps=20, image_size=128, repo_id="bench/writer")
        for start in range(0, total, block):
            began = cpu_seconds()
            for k in range(start, min(start + block, total)):
                writer.add(episodes[k % len(episodes)])
            costs.append((cpu_seconds() - began) / (min(start + block, total) - start))
        began = cpu_seconds()
        root = writer.finish()
        finish = cpu_seconds() - began
        videos = list((root / "videos").rglob("*.mp4"))
        reading = read_cost(root)
        return {"writing_file_mb": writing_mb, "gathered": gather, "preset": preset,
                "core_seconds_per_episode_by_block": [round(c, 3) for c in costs], "mean": round(float(np.mean(costs)), 3),
                "finish_core_seconds": round(finish, 2), "with_finish": round(float(np.mean(costs)) + finish / total, 3),
                "video_files": len(videos), "video_mb": round(sum(v.stat().st_size for v in videos) / 1e6, 2), "reading": reading}


READER = """
import json, os, resource, sys, time
import slipdiff.lerobot_io as io
LeRobotDataset = io.import_lerobot()
ds = LeRobotDataset("bench/writer", root=sys.argv[1])
starts = ds.meta.episodes["dataset_from_index"]
began = time.perf_counter()
for i in starts:
    ds[int(i)]
print(json.dumps({"open_files": len(os.listdir("/proc/self/fd")), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                  "seconds_per_frame": round((time.perf_counter() - began) / len(starts), 4)}))
"""


def read_cost(root: Path) -> dict:
    """What a fresh process reading each episode's first frame of the dataset at `root` holds after."""
    out = subprocess.run([sys.executable, "-c", READER, str(root)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def encode_cost(frames: np.ndarray, preset: str) -> tuple[float, int]:
    """CPU ms a frame to encode `frames` (T, H, W, 3) at x264's `preset` as lerobot's encoder does, and bytes."""
    import av
    from lerobot.datasets.video_utils import _get_codec_options
    from PIL import Image

    out = io.BytesIO()
    began = time.process_time()
    with av.open(out, "w", format="mp4") as clip:
        options = {**_get_codec_options("h264", 2, 30), "threads": str(lerobot_io.ENCODER_THREADS), "preset": preset}
        stream = clip.add_stream("h264", 20, options=options)
        stream.pix_fmt, stream.width, stream.height = "yuv420p", frames.shape[2], frames.shape[1]
        for t, image in enumerate(frames):
            frame = av.VideoFrame.from_image(Image.fromarray(image))
            frame.pts, frame.time_base = t, Fraction(1, 20)
            for packet in stream.encode(frame):
                clip.mux(packet)
        for packet in stream.encode():
            clip.mux(packet)
    return (time.process_time() - began) / len(frames) * 1e3, len(out.getvalue())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=150)
    parser.add_argument("--block", type=int, default=25)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    lerobot_io.import_lerobot()
    from lerobot.datasets.utils import DEFAULT_VIDEO_FILE_SIZE_IN_MB

    episodes = rollout_episodes(4)
    preset = lerobot_io.VIDEO_PRESET
    ways = {"lerobot": (DEFAULT_VIDEO_FILE_SIZE_IN_MB, False), "appends_2mb": (2, False),
            "file_per_episode": (lerobot_io.WRITING_VIDEO_FILE_MB, False), "slipdiff": (lerobot_io.WRITING_VIDEO_FILE_MB, True)}
    growth = {name: block_costs(episodes, args.episodes, args.block, mb, gather, preset) for name, (mb, gather) in ways.items()}
    for name, r in growth.items():
        print(f"{name:>16} ({r['video_files']} files): " + " ".join(f"{c:.3f}" for c in r["core_seconds_per_episode_by_block"])
              + f", finishing {r['finish_core_seconds']:.2f} s; {r['with_finish']:.3f} an episode with it; reading holds "
              + f"{r['reading']['open_files']} files open, {r['reading']['peak_rss_mb']} MB", flush=True)
    frames = np.concatenate([ep["images"][c] for ep in episodes for c in sorted(ep["images"])])
    rounds = {p: [] for p in ("medium", preset)}
    for _ in range(args.rounds):
        for p in rounds:
            rounds[p].append(encode_cost(frames, p))
    presets = {p: {"ms_per_frame": round(min(ms for ms, _ in rs), 4), "kb_per_camera_episode": round(rs[0][1] / 1e3 / (len(frames) / 300), 1)}
               for p, rs in rounds.items()}
    for p, r in presets.items():
        print(f"x264 {p:>9}: {r['ms_per_frame']:.3f} CPU ms a frame, {r['kb_per_camera_episode']:.1f} kB a camera's episode")
    print(json.dumps({"episodes": args.episodes, "block": args.block, "image_size": 128, "writers": growth,
                      "x264_presets": presets}))


if __name__ == "__main__":
    main()
