"""What writing an episode costs in lerobot's writer: as the dataset grows, at lerobot's video file
size limit and at slipdiff's (`lerobot_io.VIDEO_FILE_MB`); and what x264 spends on a camera's frames at
its default preset and at slipdiff's (`lerobot_io.VIDEO_PRESET`). One run, the baselines beside.

lerobot appends each episode's video to the camera's latest MP4 file by copying that whole file, until
the file reaches the limit; an episode then costs more to write the more episodes that file holds.
Episodes: the mug's rollouts of 4 variants, cameras at 128 px, repeated. Writer figures are
core-seconds an episode (CPU time of all threads), for each block of --block episodes of --episodes.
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


def block_costs(episodes: list[dict], total: int, block: int, file_mb: int, preset: str) -> dict:
    """Write `total` episodes: core-seconds an episode for each block of `block`, the video files and MB."""
    lerobot_io.VIDEO_FILE_MB, lerobot_io.VIDEO_PRESET = file_mb, preset
    costs = []
    with tempfile.TemporaryDirectory() as tmp:
        writer = lerobot_io.EpisodeWriter(Path(tmp) / "dataset", fps=20, image_size=128, repo_id="bench/writer")
        for start in range(0, total, block):
            began = cpu_seconds()
            for k in range(start, min(start + block, total)):
                writer.add(episodes[k % len(episodes)])
            costs.append((cpu_seconds() - began) / (min(start + block, total) - start))
        videos = list((writer.finish() / "videos").rglob("*.mp4"))
        return {"video_file_mb": file_mb, "preset": preset, "core_seconds_per_episode_by_block": [round(c, 3) for c in costs],
                "mean": round(float(np.mean(costs)), 3), "video_files": len(videos),
                "video_mb": round(sum(v.stat().st_size for v in videos) / 1e6, 2)}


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
    ours, preset = lerobot_io.VIDEO_FILE_MB, lerobot_io.VIDEO_PRESET
    growth = {name: block_costs(episodes, args.episodes, args.block, mb, preset)
              for name, mb in (("lerobot", DEFAULT_VIDEO_FILE_SIZE_IN_MB), ("slipdiff", ours))}
    for name, r in growth.items():
        print(f"{name:>9} ({r['video_file_mb']} MB files, {r['video_files']} files): "
              + " ".join(f"{c:.3f}" for c in r["core_seconds_per_episode_by_block"]), flush=True)
    frames = np.concatenate([ep["images"][c] for ep in episodes for c in sorted(ep["images"])])
    rounds = {p: [] for p in ("medium", preset)}
    for _ in range(args.rounds):
        for p in rounds:
            rounds[p].append(encode_cost(frames, p))
    presets = {p: {"ms_per_frame": round(min(ms for ms, _ in rs), 4), "kb_per_camera_episode": round(rs[0][1] / 1e3 / (len(frames) / 300), 1)}
               for p, rs in rounds.items()}
    for p, r in presets.items():
        print(f"x264 {p:>9}: {r['ms_per_frame']:.3f} CPU ms a frame, {r['kb_per_camera_episode']:.1f} kB a camera's episode")
    print(json.dumps({"episodes": args.episodes, "block": args.block, "image_size": 128, "file_limit": growth,
                      "x264_presets": presets}))


if __name__ == "__main__":
    main()
