"""LeRobot datasets (v3.0 format, written by lerobot itself): source demonstrations in and out.

Per frame: `observation.state` (7 arm joints + 2 fingers, measured; the opening is the fingers' sum),
`action` (the commanded joint and finger targets), `observation.object_pose` and
`observation.tcp_pose` (x, y, z, qx, qy, qz, qw in the robot base frame) and the task string. What is
constant over a demonstration (the grasp, the contacts as surface points of the canonical mesh, start
and goal poses, the steps of each phase) goes into `meta/slipdiff.json` beside lerobot's metadata.
(Features of shape (1,) are left out: lerobot 0.4.4 cannot encode them with numpy 2.)

lerobot 0.4.4 is the last release for Python 3.11 and pins an older torch; slipdiff installs it
without its dependencies (see the Makefile). Its import of torchvision then needs two operator
schemas that PyPI's CUDA torchvision registers from a native library that cannot load beside the CPU
torch; `import_lerobot` defines them first when they are missing.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import roma
import torch

from .demo import PHASES, Demo, demo_from_trajectory
from .errors import SlipdiffError
from .sim.criteria import Phases

ROBOT_TYPE = "franka_panda"
STATE_NAMES = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]
POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
META_FILE = "meta/slipdiff.json"

DEMO_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
    "action": {"dtype": "float32", "shape": (9,), "names": STATE_NAMES},
    "observation.object_pose": {"dtype": "float32", "shape": (7,), "names": POSE_NAMES},
    "observation.tcp_pose": {"dtype": "float32", "shape": (7,), "names": POSE_NAMES},
}


_TORCHVISION_SCHEMAS = torch.library.Library("torchvision", "FRAGMENT")


def import_lerobot():
    """The `LeRobotDataset` class, importable beside the CPU build of torch."""
    import sys

    try:
        import torchvision  # noqa: F401
    except RuntimeError:  # "operator torchvision::nms does not exist": its native library did not load
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        _TORCHVISION_SCHEMAS.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _TORCHVISION_SCHEMAS.define("qnms(Tensor qdets, Tensor scores, float iou_threshold) -> Tensor")
    except ImportError:  # lerobot reports what is missing below
        pass
    try:
        import datasets

        datasets.disable_progress_bars()
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as exc:
        raise SlipdiffError(f"LeRobot datasets need the 'lerobot' package ({exc}); run `make setup`") from None
    return LeRobotDataset


def pose_to_vector(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 7): position and unit quaternion (x, y, z, w)."""
    q = roma.rotmat_to_unitquat(torch.as_tensor(T[..., :3, :3])).numpy()
    return np.concatenate([T[..., :3, 3], q], -1)


def vector_to_pose(v: np.ndarray) -> np.ndarray:
    """(..., 7) -> (..., 4, 4), the inverse of `pose_to_vector`."""
    v = np.asarray(v, dtype=np.float64)
    T = np.zeros(v.shape[:-1] + (4, 4))
    T[..., :3, :3] = roma.unitquat_to_rotmat(torch.as_tensor(v[..., 3:])).numpy()
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T


def _meta(demo: Demo) -> dict:
    return {"name": demo.name, "width": demo.width, "metres_per_unit": demo.metres_per_unit,
            "phases": vars(demo.phases), "phase_names": [p[0] for p in PHASES], "figures": demo.figures,
            "phase_steps": np.bincount(demo.phase, minlength=len(PHASES)).tolist(),
            "grasp": demo.grasp.tolist(), "contact_faces": demo.contact_faces.tolist(),
            "contact_barycentric": demo.contact_barycentric.tolist(), "contact_points": demo.contact_points.tolist(),
            "start_pose": demo.start_pose.tolist(), "goal_pose": demo.goal_pose.tolist(), "centre": demo.centre.tolist()}


def save_demo(demo: Demo, root, *, repo_id: str | None = None, task: str | None = None) -> Path:
    """Write `demo` as a one-episode LeRobot dataset at `root`, atomically (a new folder or nothing)."""
    LeRobotDataset = import_lerobot()
    root = Path(root)
    if root.exists():
        raise SlipdiffError(f"{root} exists; remove it or choose another folder")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}.")) / "dataset"
    try:
        ds = LeRobotDataset.create(repo_id or f"slipdiff/{demo.name}_source", fps=int(round(demo.fps)),
                                   features=DEMO_FEATURES, root=staging, robot_type=ROBOT_TYPE, use_videos=False)
        task = task or f"pick up the {demo.name.replace('_', ' ')} and place it at the goal"
        objects, tcps = pose_to_vector(demo.object_poses), pose_to_vector(demo.tcp_poses)
        for t in range(demo.steps):
            ds.add_frame({"observation.state": demo.joints[t].astype(np.float32),
                          "action": demo.actions[t].astype(np.float32),
                          "observation.object_pose": objects[t].astype(np.float32),
                          "observation.tcp_pose": tcps[t].astype(np.float32),
                          "task": task})
        ds.save_episode()
        ds.finalize()
        (staging / META_FILE).write_text(json.dumps(_meta(demo), indent=1))
        os.replace(staging, root)
    finally:
        shutil.rmtree(staging.parent, ignore_errors=True)
    return root


def load_demo(root, *, episode: int = 0, mesh=None, object_pose_key: str = "observation.object_pose") -> Demo:
    """A source demo from a LeRobot dataset.

    A dataset written by `save_demo` carries everything. Any other Panda dataset (a teleoperated demo)
    works given the object's `mesh` (at real size): its frames need `observation.state` (7 arm joints
    and 2 fingers) and the object pose under `object_pose_key` (x, y, z, qx, qy, qz, qw, robot base
    frame); grasp, contacts and phases are then inferred (`demo.demo_from_trajectory`).
    """
    LeRobotDataset = import_lerobot()
    root = Path(root)
    meta_path = root / META_FILE
    if not meta_path.is_file() and mesh is None:
        raise SlipdiffError(f"{root}: not a slipdiff source demo (no {META_FILE}); record one with `slipdiff demo`, "
                            "or pass the object's mesh to infer grasp and phases")
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
        ds = LeRobotDataset(f"slipdiff/{meta['name'] if meta else root.name}", root=root)
        frames = ds.hf_dataset.with_format("numpy")
        rows = frames.filter(lambda e: e == episode, input_columns="episode_index")
        column = lambda k: np.asarray(rows[k], dtype=np.float64)  # noqa: E731
        if len(rows) == 0:
            raise SlipdiffError(f"{root}: no episode {episode}")
        state, objects = column("observation.state"), vector_to_pose(column(object_pose_key))
        actions = column("action") if "action" in rows.column_names else None
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise SlipdiffError(f"{root}: unreadable LeRobot dataset ({type(exc).__name__}: {exc})") from None
    if meta is None:
        return demo_from_trajectory(mesh, float(ds.fps), objects, state, actions)
    phase = np.repeat(np.arange(len(meta["phase_steps"])), meta["phase_steps"])
    if len(phase) != len(state):
        raise SlipdiffError(f"{root}: episode {episode} has {len(state)} frames, its phases {len(phase)}")
    return Demo(meta["name"], float(ds.fps), objects, vector_to_pose(column("observation.tcp_pose")),
                state[:, 7:].sum(1), state, actions, phase, Phases(**meta["phases"]),
                np.asarray(meta["grasp"]), float(meta["width"]), np.asarray(meta["contact_faces"], np.int64),
                np.asarray(meta["contact_barycentric"]), np.asarray(meta["contact_points"]),
                np.asarray(meta["start_pose"]), np.asarray(meta["goal_pose"]), np.asarray(meta["centre"]),
                float(meta["metres_per_unit"]), meta.get("figures", {}))


IMAGE_KEY = "observation.images.front"


def episode_features(image_size: int) -> dict:
    """Features of augmented episodes: the source demo's, a camera, the variant's edits, a success flag."""
    return {
        "observation.state": DEMO_FEATURES["observation.state"],
        "action": DEMO_FEATURES["action"],
        "observation.object_pose": DEMO_FEATURES["observation.object_pose"],
        IMAGE_KEY: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        "variant.edit_set": {"dtype": "string", "shape": (1,), "names": None},
        "episode.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


def write_episodes(root, episodes: list[dict], *, fps: float, image_size: int, repo_id: str) -> Path:
    """Build a LeRobot dataset of `episodes` in a new folder next to `root` and point `root` at it.

    root is a symbolic link swapped atomically (os.replace), so whoever opens it sees the previous
    complete dataset or the new complete one, never a half-written one. Each episode is a dict with
    state (T, 9), action (T, 9), object_pose (T, 7), frames (T, H, W, 3) uint8, edit_set (JSON text),
    success (bool), task (text) and object / variant for `meta/slipdiff_episodes.json`.
    """
    LeRobotDataset = import_lerobot()
    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    if root.exists() and not root.is_symlink():
        raise SlipdiffError(f"{root} is not a dataset written by slipdiff; move it away")
    build = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}-"))
    target = build / "lerobot"
    ds = LeRobotDataset.create(repo_id, fps=int(round(fps)), features=episode_features(image_size), root=target,
                               robot_type=ROBOT_TYPE, use_videos=False)
    index = []
    for k, ep in enumerate(episodes):
        for t in range(len(ep["state"])):
            ds.add_frame({"observation.state": ep["state"][t].astype(np.float32),
                          "action": ep["action"][t].astype(np.float32),
                          "observation.object_pose": ep["object_pose"][t].astype(np.float32),
                          IMAGE_KEY: ep["frames"][t], "variant.edit_set": ep["edit_set"],
                          "episode.success": np.array([bool(ep["success"])]), "task": ep["task"]})
        index.append({"episode_index": k, "object": ep["object"], "variant": int(ep["variant"]),
                      "success": bool(ep["success"]), "cause": ep.get("cause"), "edit_set": json.loads(ep["edit_set"])})
        with warnings.catch_warnings():  # lerobot's statistics convert the bool flag to uint8 and say so
            warnings.simplefilter("ignore", RuntimeWarning)
            ds.save_episode()
    ds.finalize()
    (target / "meta" / "slipdiff_episodes.json").write_text(json.dumps(index, indent=1))
    link = root.parent / f".{root.name}.link"
    if link.is_symlink() or link.exists():
        link.unlink()
    os.symlink(target.relative_to(root.parent), link)
    previous = root.resolve() if root.is_symlink() else None
    os.replace(link, root)
    if previous is not None and previous != target.resolve():
        shutil.rmtree(previous.parent, ignore_errors=True)
    return root


def push(out, repo_id: str, *, private: bool = False) -> str:
    """Push ``OUT/dataset`` (from `slipdiff generate`) to the Hugging Face Hub as `repo_id`, through
    lerobot's own `push_to_hub`. Needs network access and a Hub token (`huggingface-cli login`)."""
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise SlipdiffError(f"--repo-id must look like USER/NAME, got {repo_id!r}")
    root = Path(out) / "dataset"
    if not (root / "meta" / "info.json").is_file():
        raise SlipdiffError(f"{root} is not a finished dataset; run `slipdiff generate --out {out}` first")
    LeRobotDataset = import_lerobot()
    ds = LeRobotDataset(repo_id, root=root.resolve())
    ds.push_to_hub(private=private, tags=["slipdiff", "franka_panda", "augmentation"])
    return f"https://huggingface.co/datasets/{repo_id}"
