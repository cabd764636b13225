"""CPU seconds per validated episode of the main job, stage by stage, each stage measured alone.

`benchmarks/pipeline.py` gives the main job's wall time, in which the stages overlap and share the
cores; this prints what each stage costs in core-seconds (process CPU time, all threads and child
processes counted) per episode of the built-in mug (300 frames, cameras at --image-size), so that a
user can size a cluster and see where the time goes:
- prepare: what the main job does for an object before its rollouts (`pipeline.prepare_object`: the
  region detection, the deformation of --variants variants in float64 with their quality scores,
  transfer, collision checks, IK and the rollouts' jobs), per variant;
- simulate: the whole-robot collision check and the MuJoCo rollout without cameras;
- cameras: what rendering the front and wrist cameras at every frame adds (and, as the baselines,
  what it adds with every geom drawn: `cameras_without_culling`, the frustum culling of
  `slipdiff.sim.culling` turned off; with the front camera drawing the object's whole camera
  surface, not its far one: `cameras_without_far_surface`; and with the robot drawn through its
  collision meshes, not their lighter twins of `slipdiff.sim.scene`: `cameras_without_robot_twins`);
- store: the object's surface samples placed frame by frame and the resumable work file of a finished
  episode (`slipdiff.packed`, zstd), as the main job keeps it (and, as the baseline, the same arrays
  in an .npz deflated at zlib's fastest level, the work files before stop 40: `store_zlib_npz`);
- write: the LeRobot dataset writer (`EpisodeWriter`), H.264 videos and PNG frames;
- with one camera (`generate --cameras front`): what rendering the front camera alone adds
  (`cameras_front_only`) and the video writer's cost for it (`write_video_front_only`), printed
  beside with the total they make (`total_front_only`, the store counted at both cameras').
Torch runs on one thread, as in the main job's worker processes (two workers on two cores), so
torch's threading adds no CPU time the main job does not spend.
Last line: one JSON object, with the episodes per hour that 2 cores would make were the stages all
that ran (no start-up, no report pictures).
Run: python benchmarks/episode_cost.py [--variants 24] [--image-size 128]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from slipdiff.correspondence import points_in_world
from slipdiff.lerobot_io import EpisodeWriter, pose_to_vector
from slipdiff.packed import write_arrays
from slipdiff.pipeline import Config, Source, prepare_object
from slipdiff.sim import culling, scene
from slipdiff.sim.replay import actions_from_targets
from slipdiff.sim.scene import CAMERAS
from slipdiff.sim.validate import run_job


# printed beside, not in the total
BASELINES = ("cameras_without_culling", "cameras_without_far_surface", "cameras_without_robot_twins", "store_zlib_npz", "write_png", "cameras_front_only", "write_video_front_only")
FRONT = ("front",)


def cpu_seconds() -> float:
    """CPU time of this process (all its threads) and of its finished child processes."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def timed(fn, *args, **kwargs):
    start = cpu_seconds()
    out = fn(*args, **kwargs)
    return out, cpu_seconds() - start


def zlib_npz(path: Path, **arrays) -> None:
    """The baseline work file: an .npz whose members are deflated at zlib's fastest level."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, value in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def episode_of(job, object_points: np.ndarray, rollout) -> dict:
    """The episode the main job writes for a rollout (object_points: its surface samples frame by frame)."""
    return {"state": rollout.qpos, "action": actions_from_targets(job.q, job.fingers),
            "object_pose": pose_to_vector(rollout.object_poses), "object_points": object_points, "images": rollout.images,
            "edit_set": json.dumps({"name": "benchmark"}), "task": "pick up the mug and place it at the goal",
            "success": True, "object": "mug", "variant": 0}


def patched(owner, name: str, value, fn, *args):
    """fn(*args) with owner.name set to value (a baseline's way), put back after."""
    kept = getattr(owner, name)
    setattr(owner, name, value)
    try:
        return fn(*args)
    finally:
        setattr(owner, name, kept)


# the baselines: every geom drawn in every camera's frame (no culling); the robot's collision meshes drawn
UNCULLED = (culling.FrustumCulling, "outside", lambda self, data, camera: np.zeros(0, np.int64))
UNTWINNED = (scene, "_camera_twins", lambda spec: None)


def writer_cost(episodes: list[dict], image_size: int, images: str, cameras=CAMERAS) -> float:
    """CPU seconds per episode of writing `episodes` (the first one, which creates the dataset, not counted)."""
    with tempfile.TemporaryDirectory() as tmp:
        writer = EpisodeWriter(Path(tmp) / "dataset", fps=20, image_size=image_size, repo_id="bench/cost", images=images,
                               cameras=cameras)
        writer.add(episodes[0])
        start = cpu_seconds()
        for ep in episodes[1:]:
            writer.add(ep)
        cost = (cpu_seconds() - start) / (len(episodes) - 1)
        writer.finish()
    return cost


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=24)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        config = Config([{"name": "mug"}], variants=args.variants, image_size=args.image_size)
        prepare_object(Source("mug"), Path(tmp), config)  # warm: the demo and the convex parts in their caches
        prepared, prepare = timed(prepare_object, Source("mug"), Path(tmp), config)
    jobs = [(job, points) for b, _, job, points, _ in prepared.todo if b > 0]  # the variants, not the canonical
    simulate, cameras, unculled, near, untwinned, front, store, zlib_store, episodes = ([] for _ in range(9))
    for job, points in jobs:
        (_, rollout), plain = timed(run_job, dataclasses.replace(job, image_size=0))
        simulate.append(plain)
        if args.image_size:
            seen_job = dataclasses.replace(job, image_size=args.image_size)
            (_, rollout), seen = timed(run_job, seen_job)
            cameras.append(seen - plain)
            unculled.append(timed(patched, *UNCULLED, run_job, seen_job)[1] - plain)
            near.append(timed(run_job, dataclasses.replace(seen_job, far_surface=None))[1] - plain)
            untwinned.append(timed(patched, *UNTWINNED, run_job, seen_job)[1] - plain)
            front.append(timed(run_job, dataclasses.replace(seen_job, cameras=FRONT))[1] - plain)
        if rollout is not None:
            object_points, placing = timed(points_in_world, points, prepared.faces, prepared.samples, rollout.object_poses)
            episodes.append(episode_of(job, object_points, rollout))
            store.append(placing)
            zlib_store.append(placing)
    with tempfile.TemporaryDirectory() as tmp:
        for k, ep in enumerate(episodes):
            arrays = {key: v for key, v in ep.items() if isinstance(v, np.ndarray)}
            images = {f"images_{c}": v for c, v in ep["images"].items()}
            store[k] += timed(write_arrays, Path(tmp) / f"{k}.arrays", **arrays, **images)[1]
            zlib_store[k] += timed(zlib_npz, Path(tmp) / f"{k}.npz", **arrays, **images)[1]
    figures = {"prepare": prepare / args.variants, "simulate": float(np.mean(simulate)),
               "cameras": float(np.mean(cameras)) if cameras else 0.0,
               "cameras_without_culling": float(np.mean(unculled)) if unculled else 0.0,
               "cameras_without_far_surface": float(np.mean(near)) if near else 0.0,
               "cameras_without_robot_twins": float(np.mean(untwinned)) if untwinned else 0.0,
               "store": float(np.mean(store)), "store_zlib_npz": float(np.mean(zlib_store)),
               "write_video": writer_cost(episodes, args.image_size, "video"),
               "write_png": writer_cost(episodes, args.image_size, "png"),
               "cameras_front_only": float(np.mean(front)) if front else 0.0,
               "write_video_front_only": writer_cost(episodes, args.image_size, "video", FRONT)}
    per_episode = sum(v for k, v in figures.items() if k not in BASELINES)
    front_only = (per_episode - figures["cameras"] - figures["write_video"] + figures["cameras_front_only"]
                  + figures["write_video_front_only"])
    print(f"{'stage':<24} {'core-s per episode':>18}   (mug, {len(episodes)} episodes, cameras {args.image_size} px)")
    for name, value in figures.items():
        print(f"{name:<24} {value:>18.3f}")
    print(f"{'total':<24} {per_episode:>18.3f}   (with video; 2 cores: {7200 / per_episode:.0f} episodes per hour)")
    print(f"{'total_front_only':<24} {front_only:>18.3f}   (the front camera alone: {7200 / front_only:.0f} episodes per hour)")
    print(json.dumps({"object": "mug", "episodes": len(episodes), "variants": args.variants, "image_size": args.image_size,
                      "core_seconds_per_episode": {k: round(v, 4) for k, v in figures.items()},
                      "total_core_seconds": round(per_episode, 4),
                      "episodes_per_hour_on_2_cores": round(7200 / per_episode, 1),
                      "total_core_seconds_front_only": round(front_only, 4),
                      "episodes_per_hour_on_2_cores_front_only": round(7200 / front_only, 1)}))


if __name__ == "__main__":
    main()
