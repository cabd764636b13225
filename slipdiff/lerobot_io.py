"""LeRobot datasets (v3.0 format, written by lerobot itself): source demonstrations in and out.

Per frame: `observation.state` (7 arm joints + 2 fingers, measured at frame t; the opening is the
fingers' sum), `action` (what is commanded after observing frame t: the joint and finger targets that
the robot reaches at frame t + 1, the behaviour-cloning convention), `observation.object_pose` and
`observation.tcp_pose` (x, y, z, qx, qy, qz, qw in the robot base frame) and the task string. What is
constant over a demonstration (the grasp, the contacts as surface points of the canonical mesh, start
and goal poses, the steps of each phase) goes into `meta/slipdiff.json` beside lerobot's metadata,
with the dataset format (FORMAT; format 1, before the action convention was fixed, had action[t] =
the targets already reached at frame t, and is read by shifting its actions).
(Features of shape (1,) are left out: lerobot 0.4.4 cannot encode them with numpy 2.)

lerobot 0.4.4 is the last release for Python 3.11 and pins an older torch; slipdiff installs it
without its dependencies, beside the torch / torchvision pair that imports (see the Makefile).
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import roma
import torch

from . import lerobot_fixes
from .atomic import new_folder, usual_permissions
from .defaults import CAMERAS, IMAGE_FORMATS
from .demo import PHASES, Demo, demo_from_trajectory
from .errors import SlipdiffError
from .sim.criteria import Phases
from .video_files import gather_videos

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
POINTS_KEY = "observation.object_points"


def points_feature(count: int) -> dict:
    """The object's surface points, (count, 3) in the robot base frame, the same points in every frame."""
    return {"dtype": "float32", "shape": (count, 3), "names": ["points", "xyz"]}


FORMAT = 2
ACTION_CONVENTION = "action[t] is commanded after observing frame t: the joint and finger targets reached at frame t + 1"


def import_lerobot():
    """The `LeRobotDataset` class, with slipdiff's fixes of lerobot 0.4.4 in place (`lerobot_fixes`), or
    a one-line error saying how to install lerobot."""
    try:
        lerobot_fixes.apply()
        from lerobot.datasets import lerobot_dataset
    except (ImportError, RuntimeError) as exc:
        raise SlipdiffError(f"LeRobot datasets need the 'lerobot' package ({exc}); run `make setup`") from None
    return lerobot_dataset.LeRobotDataset


def open_dataset(root, repo_id: str = "slipdiff/dataset"):
    """A `LeRobotDataset` read from the folder `root`, offline: a folder that holds no dataset is a
    one-line error (lerobot would go to the Hub for it)."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise SlipdiffError(f"{root} is not a LeRobot dataset (no meta/info.json); give the folder that "
                            "`slipdiff generate` (OUT/dataset) or `slipdiff demo --out` wrote")
    try:
        ds = import_lerobot()(repo_id, root=root)
    except (OSError, ValueError, KeyError) as exc:
        raise SlipdiffError(f"{root}: unreadable LeRobot dataset ({type(exc).__name__}: {exc})") from None
    if ds.meta.video_keys:
        check_video_decoding(root / ds.meta.get_video_file_path(0, ds.meta.video_keys[0]))
    return ds


def check_video_decoding(video: Path) -> None:
    """A one-line error where lerobot's video decoder (torchcodec) cannot open `video`: it needs
    FFmpeg's shared libraries on the machine."""
    try:
        from torchcodec.decoders import VideoDecoder

        VideoDecoder(str(video))
    except Exception as exc:  # torchcodec says it in a page of traceback text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SlipdiffError(f"cannot decode {video.name} ({first}): lerobot decodes videos with torchcodec, which needs "
                            "FFmpeg's libraries (`make system`, or apt install ffmpeg); or write the dataset with "
                            "--images png") from None


def pose_to_vector(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 7): position and unit quaternion (x, y, z, w)."""
    q = roma.rotmat_to_unitquat(torch.tensor(T[..., :3, :3])).numpy()  # a copy: Ray hands out read-only arrays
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
    return {"kind": "source", "format": FORMAT, "action": ACTION_CONVENTION, "name": demo.name, "width": demo.width, "metres_per_unit": demo.metres_per_unit,
            "phases": vars(demo.phases), "phase_names": [p[0] for p in PHASES], "figures": demo.figures,
            "phase_steps": np.bincount(demo.phase, minlength=len(PHASES)).tolist(),
            "grasp": demo.grasp.tolist(), "contact_faces": demo.contact_faces.tolist(),
            "contact_barycentric": demo.contact_barycentric.tolist(), "contact_points": demo.contact_points.tolist(),
            "start_pose": demo.start_pose.tolist(), "goal_pose": demo.goal_pose.tolist(), "centre": demo.centre.tolist()}


def save_demo(demo: Demo, root, *, mesh=None, repo_id: str | None = None, task: str | None = None,
              points: int = 256) -> Path:
    """Write `demo` as a one-episode LeRobot dataset at `root`, atomically (a new folder or nothing).
    With the demo's `mesh`, each frame also has the object's surface points (observation.object_points,
    as the augmented datasets and the transform give them)."""
    from .correspondence import points_in_world, surface_samples
    from .demo import object_points

    LeRobotDataset = import_lerobot()
    root = Path(root)
    if root.exists():
        raise SlipdiffError(f"{root} exists; remove it or choose another folder")
    features = dict(DEMO_FEATURES)
    if mesh is not None:
        features[POINTS_KEY] = points_feature(points)
        cloud = points_in_world(object_points(mesh), mesh.faces.numpy(), surface_samples(mesh, points), demo.object_poses)
    staging = new_folder(root.parent, f".{root.name}.") / "dataset"
    try:
        ds = LeRobotDataset.create(repo_id or f"slipdiff/{demo.name}_source", fps=int(round(demo.fps)),
                                   features=features, root=staging, robot_type=ROBOT_TYPE, use_videos=False)
        task = task or f"pick up the {demo.name.replace('_', ' ')} and place it at the goal"
        objects, tcps = pose_to_vector(demo.object_poses), pose_to_vector(demo.tcp_poses)
        for t in range(demo.steps):
            frame = {"observation.state": demo.joints[t].astype(np.float32),
                     "action": demo.actions[t].astype(np.float32),
                     "observation.object_pose": objects[t].astype(np.float32),
                     "observation.tcp_pose": tcps[t].astype(np.float32),
                     "task": task}
            if mesh is not None:
                frame[POINTS_KEY] = cloud[t]
            ds.add_frame(frame)
        ds.save_episode()
        ds.finalize()
        (staging / META_FILE).write_text(json.dumps(_meta(demo), indent=1))
        os.chmod(staging, 0o755)
        os.replace(staging, root)
    finally:
        shutil.rmtree(staging.parent, ignore_errors=True)
    return root


def episode_rows(ds, episode: int):
    """The frames of one episode of a `LeRobotDataset`, as numpy columns."""
    frames = ds.hf_dataset.with_format("numpy")
    return frames.select(np.flatnonzero(np.asarray(frames["episode_index"]) == episode))


def load_demo(root, *, episode: int = 0, mesh=None, object_pose_key: str = "observation.object_pose") -> Demo:
    """A source demo from a LeRobot dataset.

    A dataset written by `save_demo` carries everything. Any other Panda dataset (a teleoperated demo)
    works given the object's `mesh` (at real size): its frames need `observation.state` (7 arm joints
    and 2 fingers) and the object pose under `object_pose_key` (x, y, z, qx, qy, qz, qw, robot base
    frame); grasp, contacts and phases are then inferred (`demo.demo_from_trajectory`).
    """
    root = Path(root)
    meta_path = root / META_FILE
    if not meta_path.is_file() and mesh is None:
        raise SlipdiffError(f"{root}: not a slipdiff source demo (no {META_FILE}); record one with `slipdiff demo`, "
                            "or pass the object's mesh to infer grasp and phases")
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
        if meta is not None and meta.get("kind", "source") != "source":
            raise SlipdiffError(f"{root}: a dataset of {meta['kind']} episodes, not a source demo; pass a folder "
                                "written by `slipdiff demo --out`")
        ds = open_dataset(root, f"slipdiff/{meta['name'] if meta else root.name}")
        rows = episode_rows(ds, episode)
        column = lambda k: np.asarray(rows[k], dtype=np.float64)  # noqa: E731
        if len(rows) == 0:
            raise SlipdiffError(f"{root}: no episode {episode}")
        state, objects = column("observation.state"), vector_to_pose(column(object_pose_key))
        actions = column("action") if "action" in rows.column_names else None
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise SlipdiffError(f"{root}: unreadable LeRobot dataset ({type(exc).__name__}: {exc})") from None
    if meta is None:
        return demo_from_trajectory(mesh, float(ds.fps), objects, state, actions)
    if meta.get("format", 1) < 2:  # action[t] was the target already reached at frame t
        actions = np.concatenate([actions[1:], actions[-1:]])
    phase = np.repeat(np.arange(len(meta["phase_steps"])), meta["phase_steps"])
    if len(phase) != len(state):
        raise SlipdiffError(f"{root}: episode {episode} has {len(state)} frames, its phases {len(phase)}")
    return Demo(meta["name"], float(ds.fps), objects, vector_to_pose(column("observation.tcp_pose")),
                state[:, 7:].sum(1), state, actions, phase, Phases(**meta["phases"]),
                np.asarray(meta["grasp"]), float(meta["width"]), np.asarray(meta["contact_faces"], np.int64),
                np.asarray(meta["contact_barycentric"]), np.asarray(meta["contact_points"]),
                np.asarray(meta["start_pose"]), np.asarray(meta["goal_pose"]), np.asarray(meta["centre"]),
                float(meta["metres_per_unit"]), meta.get("figures", {}))


CAMERA_KEYS = {camera: f"observation.images.{camera}" for camera in CAMERAS}  # the scene's cameras' features
IMAGE_KEY, WRIST_KEY = CAMERA_KEYS["front"], CAMERA_KEYS["wrist"]


# Videos (IMAGE_FORMATS' "video") in H.264: PyAV's own FFmpeg encodes it, and the FFmpeg 5 that
# torchcodec decodes with on Debian 12 reads it back (lerobot's default, SVT-AV1, it does not).
VIDEO_CODEC = "h264"
# x264 on one thread a camera: a 128-pixel frame is too little to share, and x264's own threads (1.5 a
# core by default) cost about 10 % more CPU time for the same video (`benchmarks/episode_cost.py`)
ENCODER_THREADS = 1
# x264's "veryfast" preset instead of its default, "medium": less CPU time for videos of about the same
# size (`benchmarks/dataset_writer.py`)
VIDEO_PRESET = "veryfast"
# lerobot appends each episode's video to the camera's latest MP4 file by copying that whole file, so an
# episode costs more to write the more the file holds. While the dataset is written, each episode's
# video has a file of its own (a limit below any episode's size: no copying); `finish` then joins them
# into files of up to VIDEO_FILE_MB, lerobot's own default, each packet copied once (`video_files`).
WRITING_VIDEO_FILE_MB = 1e-9
VIDEO_FILE_MB = 200


def episode_features(image_size: int, points: int, images: str = "video", cameras=CAMERAS) -> dict:
    """Features of augmented episodes: the source demo's, the object's points, the `cameras` (none when
    image_size is 0; lerobot "video" or "image" features as `images` says), the variant's edits, a
    success flag."""
    dtype = "video" if images == "video" else "image"
    cameras = {CAMERA_KEYS[c]: {"dtype": dtype, "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
               for c in cameras} if image_size else {}
    return {
        "observation.state": DEMO_FEATURES["observation.state"],
        "action": DEMO_FEATURES["action"],
        "observation.object_pose": DEMO_FEATURES["observation.object_pose"],
        POINTS_KEY: points_feature(points),
        **cameras,
        "variant.edit_set": {"dtype": "string", "shape": (1,), "names": None},
        "episode.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


class EpisodeWriter:
    """A LeRobot dataset built episode by episode in a new folder next to `root`; `finish` points
    `root` at it.

    root is a symbolic link swapped atomically (os.replace), so whoever opens it sees the previous
    complete dataset or the new complete one, never a half-written one (a writer that never finishes
    leaves `root` as it was). Each episode is a dict with state (T, 9), action (T, 9), object_pose
    (T, 7), object_points (T, P, 3), images {camera: (T, H, W, 3) uint8}, edit_set (JSON text),
    success (bool), task (text), and object, variant, cause, grasp and figures for
    `meta/slipdiff_episodes.json`. `meta/slipdiff.json` says the format and its conventions. The
    `cameras` (of `sim.scene.CAMERAS`) are stored as `images` says (IMAGE_FORMATS): videos are encoded
    while the frames come in.
    """

    def __init__(self, root, *, fps: float, image_size: int, repo_id: str, images: str = "video",
                 cameras=CAMERAS, extra_meta: dict | None = None):
        if images not in IMAGE_FORMATS:
            raise SlipdiffError(f"unknown --images {images!r}; choose one of {', '.join(IMAGE_FORMATS)}")
        self.root = Path(root)
        if self.root.exists() and not self.root.is_symlink():
            raise SlipdiffError(f"{self.root} is not a dataset written by slipdiff; move it away")
        self.fps, self.image_size, self.repo_id, self.images = fps, image_size, repo_id, images
        self.cameras = tuple(cameras) if image_size else ()
        self.extra_meta = extra_meta or {}
        current = self.root.resolve().parent if self.root.is_symlink() else None
        for stale in self.root.parent.glob(f".{self.root.name}-*"):  # builds of writers that never finished
            if stale.is_dir() and stale.resolve() != current:
                shutil.rmtree(stale, ignore_errors=True)
        self.index: list[dict] = []
        self._ds = self._target = None

    def _create(self, points: int):
        LeRobotDataset = import_lerobot()
        video = self.images == "video" and bool(self.cameras)
        if video:
            lerobot_fixes.quiet_encoder()
            lerobot_fixes.x264_preset(VIDEO_PRESET)
        self._target = new_folder(self.root.parent, f".{self.root.name}-") / "lerobot"
        # lerobot's streaming encoder drops a frame that finds its queue full: 0 is a queue without a
        # bound (it holds what the encoder has not taken yet)
        self._ds = LeRobotDataset.create(self.repo_id, fps=int(round(self.fps)),
                                         features=episode_features(self.image_size, points, self.images, self.cameras),
                                         root=self._target, robot_type=ROBOT_TYPE, use_videos=video, vcodec=VIDEO_CODEC,
                                         streaming_encoding=video, encoder_queue_maxsize=0,
                                         encoder_threads=ENCODER_THREADS)
        if video:
            self._ds.meta.update_chunk_settings(video_files_size_in_mb=WRITING_VIDEO_FILE_MB)

    def add(self, ep: dict) -> None:
        """Append one episode (see the class notes)."""
        if self._ds is None:
            self._create(ep["object_points"].shape[1])
        T = len(ep["state"])
        columns = {"observation.state": ep["state"].astype(np.float32), "action": ep["action"].astype(np.float32),
                   "observation.object_pose": ep["object_pose"].astype(np.float32), POINTS_KEY: ep["object_points"],
                   "variant.edit_set": [ep["edit_set"]] * T, "episode.success": np.full((T, 1), bool(ep["success"]))}
        frames = {CAMERA_KEYS[c]: ep["images"][c] for c in self.cameras}
        self.index.append({"episode_index": len(self.index), "object": ep["object"], "variant": int(ep["variant"]),
                           "success": bool(ep["success"]), "cause": ep.get("cause"), "grasp": ep.get("grasp"),
                           "figures": ep.get("figures", {}), "edit_set": json.loads(ep["edit_set"])})
        with warnings.catch_warnings():  # lerobot's statistics convert the bool flag to uint8 and say so
            warnings.simplefilter("ignore", RuntimeWarning)
            save = _save_streamed if self.images == "video" and frames else _save_frame_by_frame
            save(self._ds, columns, frames, ep["task"])

    def finish(self) -> Path | None:
        """Close the dataset and swap it in at `root`; None (and `root` as it was) without episodes."""
        if self._ds is None:
            return None
        self._ds.finalize()
        target = self._target
        gather_videos(target, VIDEO_FILE_MB)
        (target / "meta" / "slipdiff_episodes.json").write_text(json.dumps(self.index, indent=1))
        meta = {"kind": "augmented", "format": FORMAT, "action": ACTION_CONVENTION, "fps": self.fps,
                "cameras": [CAMERA_KEYS[c] for c in self.cameras],
                "images": self.images if self.image_size else None, **self.extra_meta}
        (target / META_FILE).write_text(json.dumps(meta, indent=1))
        usual_permissions(target)
        root = self.root
        link = root.parent / f".{root.name}.link"
        if link.is_symlink() or link.exists():
            link.unlink()
        os.symlink(target.relative_to(root.parent), link)
        previous = root.resolve() if root.is_symlink() else None
        os.replace(link, root)
        if previous is not None and previous != target.resolve():
            shutil.rmtree(previous.parent, ignore_errors=True)
        return root


def _save_frame_by_frame(ds, columns: dict, frames: dict, task: str) -> None:
    """Save an episode into lerobot's dataset `ds` through `add_frame`: `columns` ((T, ...) arrays or
    lists, a row a frame) and the camera `frames` ((T, H, W, 3) each) a frame at a time."""
    for t in range(len(columns["observation.state"])):
        ds.add_frame({**{key: value[t] for key, value in columns.items()},
                      **{key: images[t] for key, images in frames.items()}, "task": task})
    ds.save_episode()


def _save_streamed(ds, columns: dict, frames: dict, task: str) -> None:
    """`_save_frame_by_frame` for video cameras with lerobot's streaming encoder: the columns go to
    `save_episode(episode_data=...)` whole, and only the frames go one by one, to the encoder. The
    same dataset without `add_frame`'s per-frame checks and dictionaries: the writer alone took a
    median 0.344 against 0.363 core-s a 300-frame episode of two cameras (five interleaved runs each,
    scratch)."""
    T = len(columns["observation.state"])
    encoder = ds._streaming_encoder
    encoder.start_episode(video_keys=list(ds.meta.video_keys), temp_dir=ds.root)
    for t in range(T):
        for key, images in frames.items():
            encoder.feed_frame(key, images[t])
    buffer = ds.create_episode_buffer()
    buffer.update(columns, size=T, task=[task] * T, frame_index=list(range(T)), timestamp=[t / ds.fps for t in range(T)],
                  **{key: [None] * T for key in frames})  # lerobot's placeholders for streamed frames
    ds.save_episode(episode_data=buffer)


def write_episodes(root, episodes: list[dict], **options) -> Path | None:
    """A LeRobot dataset of `episodes` at `root`, swapped in atomically (`EpisodeWriter`, whose
    keyword options it takes: fps, image_size, repo_id, images, cameras, extra_meta)."""
    writer = EpisodeWriter(root, **options)
    for ep in episodes:
        writer.add(ep)
    return writer.finish()


def push(out, repo_id: str, *, private: bool = False) -> str:
    """Push ``OUT/dataset`` (from `slipdiff generate`) to the Hugging Face Hub as `repo_id`, through
    lerobot's own `push_to_hub`. Needs network access and a Hub token (`huggingface-cli login`)."""
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise SlipdiffError(f"--repo-id must look like USER/NAME, got {repo_id!r}")
    root = Path(out) / "dataset"
    if not (root / "meta" / "info.json").is_file():
        raise SlipdiffError(f"{root} is not a finished dataset; run `slipdiff generate --out {out}` first")
    ds = open_dataset(root.resolve(), repo_id)
    ds.push_to_hub(private=private, tags=["slipdiff", "franka_panda", "augmentation"])
    return f"https://huggingface.co/datasets/{repo_id}"
