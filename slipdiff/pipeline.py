"""The main job that `slipdiff generate` runs: variants, transfer, IK, MuJoCo validation, a LeRobot dataset.

For each object (built-ins by name, or a user's mesh with its category): its source demo (cached, the
scripted expert records it first), the category preset's variants, the demo transferred to every
variant and solved for joints, every variant replayed in MuJoCo with the camera on and judged. Each
finished episode is written at once to ``OUT/work/OBJECT/variant_NNN.arrays`` (atomically, `packed`); after every
object the report is rewritten, and the dataset ``OUT/dataset`` is written in a thread while the
rollouts run, episode by episode as they finish (`DatasetStream`), and swapped in atomically at the
end and, after an object, whenever REBUILD_SECONDS have passed since the last swap and the episodes
have doubled since (each swap's next build writes every episode again). So a killed run
leaves a dataset that loads (the last one swapped in), and the same command resumes where it
stopped, without duplicating or losing episodes. An ``OUT`` made with another configuration is
refused.
"""

from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .atomic import write_json
from .augment import augment, write_variants
from .backends import open_backend, run_now
from .correspondence import points_in_world, surface_samples
from .defaults import METRES_PER_UNIT
from .demo import FPS, cached_demo, object_points, turned_to_rest
from .devices import resolve_device
from .errors import SlipdiffError
from .lerobot_io import IMAGE_FORMATS, EpisodeWriter, pose_to_vector
from .mesh import fewer_faces, turned_upright
from .objects import builtin_names, load_object
from .packed import pack, read_arrays, unpacked, work_file, write_arrays
from .render import regions_picture
from .report import rollout_frames, write_report
from .sim import convex_parts, embed_parts
from .sim.criteria import Verdict
from .sim.replay import Rollout, actions_from_targets, targets_from_actions
from .sim.scene import CAMERA_FACES, CAMERAS, FAR_CAMERA_FACES, FAR_CAMERAS, FRICTION
from .sim.validate import Job, job_arrays, job_from_arrays, run_job, variant_job
from .transfer import STAGE2, check_collisions, solve_joints, transfer

IMAGE_SIZE = 128
TYPICAL_SIZE = {"gear": 0.06, "fastener": 0.04, "bracket": 0.08, "container": 0.1}  # m, largest extent
UNITLESS_RATIO = 5.0  # beyond this from the typical size with every unit, a file has no length unit
REBUILD_SECONDS = float(os.environ.get("SLIPDIFF_REBUILD_SECONDS", 600))
# 2: action[t] is the command after frame t (the next targets), a wrist camera, the object's points,
# per-variant records; 3: the cameras see the object's surface (before: its convex parts), so a run
# of format 2 is not resumed into one dataset with format 3's episodes; 4: work files packed with
# zstd (`packed`), not .npz; 5: the front camera sees the object through fewer triangles
# (`sim.scene.FAR_CAMERA_FACES`); 6: the table top touches as a MuJoCo plane (`sim.scene`), not a box;
# 7: the front camera sees the object through 1000 triangles, not 2000; 8: the cameras see the robot
# through lighter twins of its collision meshes (`sim.scene.ROBOT_CAMERA_SHARE`) and no longer see the
# TCP's site
FORMAT = 8
POINTS = 256  # surface points of the object per frame in observation.object_points
PREPARED_AHEAD = 2  # objects whose deformation, transfer and IK run ahead of the rollouts
# Episodes handed to the dataset writer in memory while it is behind (about 30 MB each with cameras);
# beyond these it reads them back from their work files
EPISODES_IN_MEMORY = 16


@dataclass
class Config:
    """What makes a run; a resumed run must have the same."""

    objects: list
    variants: int = 24
    seed: int = 0
    keep_failures: bool = False
    image_size: int = IMAGE_SIZE
    stage2: str = "slipdiff"
    friction: float = FRICTION
    cameras: list = field(default_factory=lambda: list(CAMERAS))
    format: int = FORMAT


@dataclass
class Source:
    """An object to process: a built-in name, or a mesh file with its category, its units or size
    (largest extent in metres) and the axis that points up in it."""

    name: str
    path: str | None = None
    category: str | None = None
    units: str | None = None
    size: float | None = None
    remesh: float | str | None = "auto"  # isotropic remeshing edge length (unit box), "auto" or None: see `prepare`
    up: str = "z"  # the file's up axis: see `demo.turned_upright`


def infer_units(extent: float, category: str | None) -> str | float:
    """The length unit that makes a mesh's largest extent closest to its category's typical size.

    Where even the best unit is off by more than UNITLESS_RATIO (a file drawn in arbitrary units, as
    CGAL's sample meshes are), the answer is a number: the metres per file unit that give the mesh
    the category's typical size.
    """
    typical = TYPICAL_SIZE.get(category, 0.08)
    best = min(METRES_PER_UNIT, key=lambda u: abs(math.log(extent * METRES_PER_UNIT[u] / typical)))
    if abs(math.log(extent * METRES_PER_UNIT[best] / typical)) <= math.log(UNITLESS_RATIO):
        return best
    return typical / extent


def set_units(mesh, units: str | None = None, size: float | None = None) -> str | None:
    """Give a mesh file its scale: `units` (m, cm, mm), or `size` (its largest extent in metres), or
    else an inferred one; returns a note saying what was inferred (None when nothing was)."""
    points = mesh.to_input_units(mesh.vertices)
    extent = float((points.amax(0) - points.amin(0)).max())
    if units is not None and size is not None:
        raise SlipdiffError(f"{mesh.name}: give --units or --size, not both")
    if size is not None:
        if not size > 0:
            raise SlipdiffError(f"{mesh.name}: --size must be a length in metres > 0, got {size}")
        mesh.units = size / extent
        return None
    if units is not None:
        mesh.units = units
        return None
    mesh.units = infer_units(extent, mesh.category)
    if isinstance(mesh.units, str):
        return f"units inferred as {mesh.units} (largest extent {extent:.4g})"
    return (f"no length unit fits (largest extent {extent:.4g}): scaled to {extent * mesh.units * 100:.0f} cm, "
            f"the typical {mesh.category or 'object'} size; pass --units or --size to choose")


def ready_for_the_table(mesh, units: str | None = None, size: float | None = None, up: str = "z"):
    """A mesh file as the simulation needs it: its scale set (`set_units`), its `up` axis turned to
    +z and, if it would tip over as drawn, turned into the pose it rests in. Returns the mesh and a
    note of what was assumed."""
    note = set_units(mesh, units, size)
    mesh, angle = turned_to_rest(turned_upright(mesh, up))
    if angle:
        note = "; ".join(filter(None, [note, f"turned {angle:.0f} degrees into the pose it rests in (as given, it tips over)"]))
    return mesh, note


def _load(source: Source):
    if source.path is None:
        return load_object(source.name), None
    mesh = load_object(source.path, remesh=source.remesh)
    mesh.name, mesh.category = source.name, source.category
    return ready_for_the_table(mesh, source.units, source.size, source.up)


def _check_config(out: Path, config: Config) -> None:
    if out.exists() and not out.is_dir():
        raise SlipdiffError(f"--out {out} is a file, not a folder; choose a folder")
    path = out / "config.json"
    if path.exists():
        try:
            previous = json.loads(path.read_text())
        except json.JSONDecodeError:
            previous = None
        if not isinstance(previous, dict):
            raise SlipdiffError(f"{path} is corrupt; remove {out} or choose another --out")
        if previous.get("format") != config.format:
            raise SlipdiffError(f"{out} holds a run of another slipdiff version (run format {previous.get('format')}; "
                                f"this one writes format {config.format}), which it cannot resume; "
                                "choose another --out or remove it")
        current = asdict(config)
        differ = [key for key in current if previous.get(key) != current[key]] + sorted(set(previous) - set(current))
        if differ:
            said = "; ".join(f"{key} {previous.get(key)!r} there, {current.get(key)!r} now" for key in differ)
            raise SlipdiffError(f"{out} holds a run with another configuration ({said}); "
                                "choose another --out or remove it")
    elif out.exists() and any(out.iterdir()):
        raise SlipdiffError(f"{out} exists and is not a slipdiff generate folder; choose another --out")
    else:
        write_json(path, asdict(config))


@dataclass
class ObjectResult:
    name: str
    category: str | None
    records: list = field(default_factory=list)  # per variant: see `_record`
    error: str | None = None
    note: str | None = None
    dropped: list = field(default_factory=list)  # edit sets that made no variant (`Augmentation.dropped`)
    filmstrip: str | None = None  # the report's frames of its rollouts, relative to OUT/report

    @property
    def variants(self) -> int:
        return len(self.records)


def _record(k: int, edit_set: str, cause: str | None, grasp: str, figures: dict) -> dict:
    """What the run knows of variant k: its edit set, verdict and cause, what Stage 2 did to the grasp
    (one of transfer.GRASP_CHANGES) and the judge's figures."""
    return {"variant": k, "edit_set": edit_set, "success": cause is None, "cause": cause, "grasp": grasp,
            "figures": figures}


def generate(sources: list[Source] | None = None, out="out", *, variants: int = 24, seed: int = 0, workers: int = 1,
             keep_failures: bool = False, image_size: int = IMAGE_SIZE, images: str = "video", cameras=CAMERAS,
             stage2: str = "slipdiff", friction: float = FRICTION, backend: str = "local", address: str | None = None,
             device="cpu", progress: bool = True) -> dict:
    """Run the main job; returns the summary also written to ``OUT/report/summary.json``.

    stage2: "slipdiff" or the paper's literal "paper" (see `transfer`); friction: the fingers'
    friction in simulation and in the judge's cones; image_size 0 renders no camera; cameras: which
    of the scene's (`sim.scene.CAMERAS`) are rendered, each an `observation.images.NAME` feature
    (rendering and encoding are about half an episode's CPU time); images: how the dataset
    stores them, "video" or "png" (not part of the run's configuration: the same folder rerun with
    the other rewrites its dataset from the finished episodes).
    backend: where the rollouts run (`slipdiff.backends`): "local", where workers > 1 runs them in
    worker processes (forked from a fork server; a script that calls this needs the usual
    ``if __name__ == "__main__":`` guard), or "ray", on a local Ray cluster of `workers` CPUs or the
    cluster at `address`. Either gives the same episodes; neither is part of the run's configuration. device: where the deformation
    and the IK run ("auto", "cpu", "cuda"; see `slipdiff.devices`), not part of the configuration either.
    """
    if variants < 1:
        raise SlipdiffError(f"--variants must be at least 1, got {variants}")
    if workers < 1:
        raise SlipdiffError(f"--workers must be at least 1, got {workers}")
    if stage2 not in STAGE2:
        raise SlipdiffError(f"unknown --stage2 {stage2!r}; choose one of {', '.join(STAGE2)}")
    if not friction > 0:
        raise SlipdiffError(f"the friction must be > 0, got {friction}")
    if images not in IMAGE_FORMATS:
        raise SlipdiffError(f"unknown --images {images!r}; choose one of {', '.join(IMAGE_FORMATS)}")
    if image_size < 0 or 0 < image_size < 16:
        raise SlipdiffError(f"--image-size must be 0 (no cameras) or at least 16 pixels, got {image_size}")
    cameras = [cameras] if isinstance(cameras, str) else list(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown or not cameras or len(set(cameras)) < len(cameras):
        raise SlipdiffError(f"--cameras must name each camera once, from {', '.join(CAMERAS)}; got {' '.join(cameras) or 'none'} "
                            "(no cameras at all: --image-size 0)")
    cameras = [c for c in CAMERAS if c in cameras]  # in the scene's order: the same run whatever order they came in
    device = resolve_device(device)
    out = Path(out)
    sources = sources or [Source(n) for n in builtin_names()]
    config = Config([asdict(s) for s in sources], variants, seed, keep_failures, image_size, stage2, friction, cameras)
    _check_config(out, config)
    seconds = Counter()
    results = []
    pool = open_backend(backend, workers, address)
    started = time.perf_counter()
    stream = DatasetStream(out, config, images)
    try:
        # objects are prepared on the backend PREPARED_AHEAD objects ahead of the rollouts, so that no
        # worker waits for the next; the first by the driver itself, as a worker would, while the
        # workers start (a local worker's imports take about 8 s) and prepare the next (on the
        # device, all by the driver, where the device is a GPU)
        prepare, first = (pool.submit, pool.run_here) if device.type == "cpu" else (run_now, run_now)
        waiting = deque(sources[1:])
        ahead = deque(prepare(prepare_object, waiting.popleft(), out, config, str(device))
                      for _ in range(min(PREPARED_AHEAD, len(waiting))))
        ahead.appendleft(first(prepare_object, sources[0], out, config, str(device)))
        for k in tqdm(range(len(sources)), desc="objects", disable=not progress):
            prepared = ahead.popleft().result()
            if waiting and len(ahead) < PREPARED_AHEAD:
                ahead.append(prepare(prepare_object, waiting.popleft(), out, config, str(device)))
            results.append(_simulate_object(prepared, out, seconds, pool, stream, progress))
            last = k == len(sources) - 1
            stream.add(results[-1], last)
            if last:
                t = time.perf_counter()
                stream.finish()
                seconds["write_wait"] += time.perf_counter() - t
            seconds["write"] = stream.seconds
            summary = write_report(out, results, dict(seconds), time.perf_counter() - started, asdict(config),
                                   stream.dataset, {"name": pool.name, "workers": pool.workers, "device": str(device)})
    finally:
        pool.shutdown()
    return summary


@dataclass
class Prepared:
    """One object made ready to simulate (`prepare_object`): its verdicts so far and the rollouts to run."""

    result: ObjectResult
    seconds: Counter
    records: dict = field(default_factory=dict)  # variant index b (0: the canonical) -> record
    todo: list = field(default_factory=list)  # (b, work file, Job, the variant's points in metres, grasp change)
    refused: list = field(default_factory=list)  # (work file, record) of variants the pre-simulation checks failed
    augmentation: object = None  # the `Augmentation`, for the report's pictures
    names: list = field(default_factory=list)  # edit-set name of each b
    edits: list = field(default_factory=list)  # edit set (dict) of each b
    faces: np.ndarray | None = None
    samples: tuple | None = None  # the surface points a policy sees, the same on every variant
    moments: np.ndarray | None = None


def prepare_object(source: Source, out: Path, config: Config, device: str = "cpu") -> Prepared:
    """Load, demo, deform, transfer, check collisions and solve the IK of one object, and make the jobs
    of the variants not yet simulated: a task of its own on the backend, so the next object is being
    prepared while this one's rollouts run. It reads finished episodes' records from `out` and writes
    nothing: the driver is the one writer."""
    seconds = Counter()
    t = time.perf_counter()
    try:
        mesh, note = _load(source)
    except SlipdiffError as exc:
        return Prepared(ObjectResult(source.name, source.category, error=str(exc)), seconds)
    prepared = Prepared(ObjectResult(mesh.name, mesh.category, note=note), seconds)
    try:
        if mesh.category is None:
            raise SlipdiffError("no category: pass --category for a mesh file")
        demo = cached_demo(mesh)
        seconds["demo"] += time.perf_counter() - t
        t = time.perf_counter()
        aug = augment(mesh, category=mesh.category, variants=config.variants, seed=config.seed, device=device)
        if not aug.variants:
            raise SlipdiffError(f"{mesh.name}: no edit set of the {mesh.category} preset makes a valid variant of this mesh "
                                f"({len(aug.dropped)} tried; the first: {aug.dropped[0]['reason']})")
    except SlipdiffError as exc:
        prepared.result.error = str(exc)
        return prepared
    prepared.augmentation, prepared.result.dropped = aug, aug.dropped
    seconds["deform"] += time.perf_counter() - t
    vertices = torch.cat([mesh.vertices[None], torch.stack([v.vertices for v in aug.variants])])
    frames = torch.cat([torch.eye(3, dtype=torch.float64).expand(1, mesh.num_vertices, 3, 3),
                        torch.stack([v.rotations for v in aug.variants])])
    t = time.perf_counter()
    # index 0: the canonical object itself, for the report
    moved = transfer(demo, mesh, vertices, frames, stage2=config.stage2)
    moved.collision = check_collisions(demo, mesh, vertices, moved)
    seconds["transfer"] += time.perf_counter() - t
    t = time.perf_counter()
    solve_joints(demo, moved, device=device)
    seconds["ik"] += time.perf_counter() - t
    canonical, prepared.faces = object_points(mesh), mesh.faces.numpy()
    prepared.samples = surface_samples(mesh, POINTS)
    parts = embed_parts(convex_parts(canonical, prepared.faces), canonical, prepared.faces)
    surface_faces = fewer_faces(canonical, prepared.faces, CAMERA_FACES) if config.image_size else None
    far = config.image_size and set(FAR_CAMERAS) & set(config.cameras)
    far_faces = fewer_faces(canonical, prepared.faces, FAR_CAMERA_FACES) if far else None
    causes = moved.causes()
    p = demo.phases
    prepared.moments = np.array([p.closed - 30, p.closed, p.lifted, (p.lifted + p.lowered) // 2, p.end])
    prepared.names = ["canonical"] + [v.edit_set.name for v in aug.variants]
    prepared.edits = [{"name": "canonical", "edits": []}] + [v.edit_set.to_dict() for v in aug.variants]
    for b in range(len(vertices)):
        path = work_file(out, mesh.name, b - 1 if b else None)
        if path.exists():
            with read_arrays(path) as done:
                prepared.records[b] = json.loads(str(done["record"]))
        elif causes[b] is not None:
            prepared.records[b] = _record(b - 1, prepared.names[b], causes[b], moved.grasp_changes[b], {})
            prepared.refused.append((path, prepared.records[b]))
        else:
            points = object_points(mesh, vertices[b])
            job = variant_job(demo, parts, points, moved, b, config.image_size, config.friction, surface_faces,
                              tuple(config.cameras), far_faces)
            if not b:  # the canonical is no episode: its cameras are seen in the report's frames only
                job = replace(job, image_frames=np.unique(prepared.moments))
            prepared.todo.append((b, path, job, points, moved.grasp_changes[b]))
    return prepared


def _simulate_object(prepared: Prepared, out: Path, seconds: Counter, pool, stream: DatasetStream,
                     progress: bool) -> ObjectResult:
    """Run the prepared object's rollouts on the backend, store each finished episode as it comes and
    hand it to the dataset writer, in variant order (with those an earlier run finished); then draw the
    report's frames of its rollouts, once (the report is rewritten after every object)."""
    pictures = out / "report"
    seconds.update(prepared.seconds)
    result, records = prepared.result, prepared.records
    if result.error is not None:
        return result
    # the rollouts go to the backend first, so that its workers run them while the driver draws
    runs = pool.map(simulate, [job for _, _, job, _, _ in prepared.todo])
    t = time.perf_counter()
    aug = prepared.augmentation
    write_variants(aug, pictures / "variants" / result.name)
    regions_picture(aug.mesh, aug.regions, pictures / "objects" / f"{result.name}.png")
    for path, record in prepared.refused:
        write_arrays(path, record=np.array(json.dumps(record)))
    seconds["pictures"] += time.perf_counter() - t
    t = time.perf_counter()
    streamed = 1  # the next variant index b to hand to the writer (0, the canonical, is no episode)
    finished: dict[int, dict] = {}  # b -> the arrays of an episode this run stored, until handed over

    def stream_through(b: int) -> None:
        nonlocal streamed
        for k in range(streamed, b + 1):
            stream.add_episode(result.name, k - 1, finished.pop(k, None))
        streamed = max(streamed, b + 1)

    for (b, path, job, points, grasp), (verdict, rollout) in tqdm(zip(prepared.todo, runs), total=len(prepared.todo),
                                                                 desc=f"simulate {result.name} ({pool.name})",
                                                                 disable=not progress, leave=False):
        records[b] = _record(b - 1, prepared.names[b], verdict.cause, grasp, verdict.figures)
        if rollout is None:  # the path collided: not simulated
            write_arrays(path, record=np.array(json.dumps(records[b])))
            stream_through(b)
            continue
        images = {f"images_{c}": v for c, v in rollout.images.items()}  # packed by the worker (`simulate`)
        arrays = {"record": np.array(json.dumps(records[b])), "state": rollout.qpos,
                  "action": actions_from_targets(job.q, job.fingers), "object_pose": pose_to_vector(rollout.object_poses),
                  "object_points": points_in_world(points, prepared.faces, prepared.samples, rollout.object_poses),
                  "edit_set": np.array(json.dumps(prepared.edits[b])), "task": np.array(_task(result.name)),
                  "moments": prepared.moments, **images}
        if rollout.image_frames is not None:  # the canonical's: the frames of the report's moments only
            arrays["image_frames"] = rollout.image_frames
        write_arrays(path, **arrays, **{f"job_{k}": v for k, v in job_arrays(job).items()})
        if b:  # the canonical (b = 0) is no episode of the dataset
            finished[b] = arrays
        stream_through(b)
    stream_through(len(prepared.names) - 1)
    seconds["simulate"] += time.perf_counter() - t
    result.records = [records[b] for b in range(1, len(records))]
    t = time.perf_counter()
    result.filmstrip = rollout_frames(out, result.name, result.records)
    seconds["pictures"] += time.perf_counter() - t
    return result


def simulate(job: Job) -> tuple[Verdict, Rollout | None]:
    """`run_job` as the main job's backend runs it: the rollout's camera frames come back packed as its
    work file stores them (`packed.Packed`), by the worker. Two 128-pixel cameras' frames are 29.5 MB
    an episode raw and about 2.3 packed: raw, pickling them cost the worker about 65 CPU ms and
    unpickling them the driver 40, and the driver packed them after (48 ms)."""
    verdict, rollout = run_job(job)
    if rollout is not None:
        rollout.images = {camera: pack(frames) for camera, frames in rollout.images.items()}
    return verdict, rollout


def _task(name: str) -> str:
    return f"pick up the {name.replace('_', ' ')} and place it at the goal"


def _episode(arrays, config: Config, name: str) -> dict | None:
    """The episode the dataset has of a variant's stored arrays (its work file, or what was written to
    it); None where it is no episode of the dataset (not simulated, or failed without keep_failures)."""
    record = json.loads(str(arrays["record"]))
    if "state" not in arrays or not (record["success"] or config.keep_failures):
        return None
    return {"state": arrays["state"], "action": arrays["action"], "object_pose": arrays["object_pose"],
            "object_points": arrays["object_points"],
            "images": {c: unpacked(arrays[f"images_{c}"]) for c in CAMERAS if f"images_{c}" in arrays},
            "edit_set": str(arrays["edit_set"]), "task": str(arrays["task"]), "object": name,
            **{key: record[key] for key in ("variant", "success", "cause", "grasp", "figures")}}


class DatasetStream:
    """OUT/dataset written in a thread while the rollouts run: each finished episode is added as it
    comes (`add_episode`), and after an object (`add`) the dataset is swapped in, at the end and, on a
    long run, whenever REBUILD_SECONDS have passed and the episodes have doubled since the last swap
    (then the next build starts over with every episode so far), so a killed run leaves the last
    complete dataset. Doubling keeps the episodes written again under the number in the dataset: a
    swap every REBUILD_SECONDS alone rewrote them all every time, quadratic in a long run's length."""

    def __init__(self, out: Path, config: Config, images: str):
        self.out, self.config, self.images = out, config, images
        self.dataset: Path | None = None  # the last dataset swapped in
        self.seconds = 0.0  # spent writing, in the thread
        self._added: list[tuple[str, int]] = []  # (object, variant) of every episode written so far
        self._queue: queue.Queue = queue.Queue()
        self._room = threading.BoundedSemaphore(EPISODES_IN_MEMORY)  # for queued episodes' arrays
        self._error: BaseException | None = None
        self._writer = self._new_writer()
        self._thread = threading.Thread(target=self._run, name="dataset writer", daemon=True)
        self._thread.start()

    def _new_writer(self) -> EpisodeWriter:
        return EpisodeWriter(self.out / "dataset", fps=FPS, image_size=self.config.image_size, images=self.images,
                             cameras=self.config.cameras,
                             repo_id="slipdiff/augmented",
                             extra_meta={"stage2": self.config.stage2, "friction": self.config.friction})

    def add_episode(self, name: str, k: int, arrays: dict | None = None) -> None:
        """Queue variant k of object `name`, its work file written: it joins the dataset if it validated
        (or, with keep_failures, if it was simulated). `arrays`, what was written to the work file, saves
        reading it back while fewer than EPISODES_IN_MEMORY queued episodes hold theirs."""
        if arrays is not None and not self._room.acquire(blocking=False):
            arrays = None
        self._queue.put(("episode", name, k, arrays))

    def add(self, result: ObjectResult, last: bool) -> None:
        """Say that an object is done, all its episodes queued; after the last one the dataset is swapped in."""
        self._queue.put(("object", result, last))

    def _run(self) -> None:
        swapped, last, in_swapped = time.perf_counter(), False, 0  # in_swapped: episodes at the last swap
        try:
            while not last:
                kind, *item = self._queue.get()
                t = time.perf_counter()
                if kind == "episode":
                    name, k, arrays = item
                    if arrays is not None:
                        self._room.release()
                    if self._write(name, k, arrays):
                        self._added.append((name, k))
                else:  # an object done
                    last = item[1]
                    if last or (t - swapped >= REBUILD_SECONDS and len(self._added) >= 2 * in_swapped):
                        self.dataset = self._writer.finish() or self.dataset
                        swapped, in_swapped = time.perf_counter(), len(self._added)
                        if not last:  # the next build starts over with every episode so far
                            self._writer = self._new_writer()
                            for name, k in self._added:
                                self._write(name, k)
                self.seconds += time.perf_counter() - t
        except BaseException as exc:  # raised in the driver by `finish`
            self._error = exc

    def _write(self, name: str, k: int, arrays: dict | None = None) -> bool:
        if arrays is None:
            with read_arrays(work_file(self.out, name, k)) as stored:
                episode = _episode(stored, self.config, name)
        else:
            episode = _episode(arrays, self.config, name)
        if episode is not None:
            self._writer.add(episode)
        return episode is not None

    def finish(self) -> Path | None:
        """Wait for the writer; the dataset's path (None when no episode validated)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self.dataset


def replay_episode(out, episode: int = 0) -> dict:
    """Replay episode `episode` of ``OUT/dataset`` open loop in MuJoCo, as a user of the dataset would:
    from its first observed state, its recorded actions (read through `LeRobotDataset`) are commanded
    one per frame, and the rollout is judged as the main job judged it. Returns the recorded and the
    replayed verdict and how far (m) the object's path strayed from the recorded one."""
    from .lerobot_io import episode_rows, open_dataset, vector_to_pose

    out = Path(out)
    root = out / "dataset"
    index_path = root / "meta" / "slipdiff_episodes.json"
    if not index_path.is_file():
        if (out / "meta" / index_path.name).is_file():  # the dataset's own folder, given for the run's
            raise SlipdiffError(f"{out} is the run's dataset; replay takes the run's folder, the --out of "
                                f"slipdiff generate: {out.parent}")
        raise SlipdiffError(f"{root} is not a dataset written by slipdiff generate (no {index_path.name})")
    index = json.loads(index_path.read_text())
    if not 0 <= episode < len(index):
        raise SlipdiffError(f"{root} has episodes 0 to {len(index) - 1}, not {episode}")
    entry = index[episode]
    work = work_file(out, entry["object"], entry["variant"])
    if not work.is_file():
        raise SlipdiffError(f"{work} is missing: the episode's object parts and goal are kept in OUT/work")
    ds = open_dataset(root, "slipdiff/augmented")
    rows = episode_rows(ds, episode)
    state = np.asarray(rows["observation.state"], np.float64)
    actions = np.asarray(rows["action"], np.float64)
    recorded = vector_to_pose(np.asarray(rows["observation.object_pose"], np.float64))
    q, fingers = targets_from_actions(state[0], actions)
    with read_arrays(work) as arrays:
        job = job_from_arrays({k[4:]: arrays[k] for k in arrays.files if k.startswith("job_")}, q[:, :7], fingers)
    verdict, rollout = run_job(job)
    drift = float(np.linalg.norm(rollout.object_poses[:, :3, 3] - recorded[:, :3, 3], axis=1).max())
    return {"episode": episode, "object": entry["object"], "variant": entry["variant"],
            "recorded": {"success": entry["success"], "cause": entry["cause"]},
            "replayed": {"success": verdict.success, "cause": verdict.cause}, "object_path_drift_m": drift}
