"""Validate transferred demonstrations in MuJoCo: one rollout per variant, judged by the paper's criteria.

The variant's collision model is the canonical object's convex parts carried through the
correspondence (`collision.PartEmbedding`), so no decomposition runs per variant. Before the rollout, the planned
path is checked for collisions of every robot link with the object and the table (`clearance`); a
path that collides is not simulated. A `Job` holds plain arrays, so rollouts can run in worker
processes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace

import mujoco
import numpy as np

from .clearance import robot_collision
from .collision import PartEmbedding
from .criteria import PHASE_NAMES, Phases, Verdict, judge
from .replay import Rollout, replay
from .scene import CAMERAS, FRICTION, ObjectModel, build_scene, surface_of

GRIPPING_PHASES = ("close", "lift", "carry", "lower", "release")


@dataclass
class Job:
    """One rollout to run: the timeline (fps, the phase of each frame and where the phases end), the
    object's parts (object frame, m), its start and goal, the intended contacts, the target path
    (T, 7) and finger targets (T,), the planned object path (T, 4, 4)."""

    fps: float
    phase: np.ndarray
    phases: Phases
    parts: list
    start: np.ndarray
    goal: np.ndarray
    contacts: np.ndarray
    q: np.ndarray
    fingers: np.ndarray
    centre: np.ndarray
    object_path: np.ndarray
    image_size: int = 0  # > 0: render the cameras (at every frame, or at image_frames), this many pixels square
    friction: float = FRICTION  # the fingers'
    cameras: tuple = field(default=CAMERAS)
    surface: tuple | None = None  # (vertices, faces) the cameras see (object frame, m); None: the parts
    far_surface: tuple | None = None  # the same through fewer faces, for the far cameras (`sim.scene.FAR_CAMERAS`)
    image_frames: np.ndarray | None = None  # the frames the cameras render (increasing); None: every frame


def gripping_frames(phase: np.ndarray) -> np.ndarray:
    """(T,) bool: the frames in which the fingers hold the object by design (phase: (T,) into PHASES)."""
    return np.isin(phase, [PHASE_NAMES.index(p) for p in GRIPPING_PHASES])


def run_job(job: Job) -> tuple[Verdict, Rollout | None]:
    """Check the path for robot collisions, then simulate and judge it; image_size > 0 renders the
    cameras (at every frame, or at the job's image_frames). A colliding path is not simulated (no rollout)."""
    surface = job.surface if job.image_size else None
    scene = build_scene(ObjectModel(job.parts, surface=surface, far_surface=job.far_surface), job.start,
                        image_size=max(job.image_size, 64), finger_friction=job.friction)
    hit = robot_collision(scene, job.q, job.fingers, job.object_path, gripping_frames(job.phase))
    if hit is not None:
        return Verdict(False, "collision", {"collision_link": hit.link, "collision_with": hit.other,
                                            "collision_frame": hit.frame, "collision_depth_m": hit.depth}), None
    # room for the model's own geoms, all a camera draws (MuJoCo's default room, 10000, took 23 of the 46 ms
    # it costs to make a renderer, once a job)
    renderer = (mujoco.Renderer(scene.model, job.image_size, job.image_size, max_geom=scene.model.ngeom)
                if job.image_size else None)
    try:
        rollout = replay(scene, job.q, job.fingers, fps=job.fps, renderer=renderer, cameras=job.cameras,
                         image_frames=job.image_frames)
    finally:
        if renderer is not None:
            renderer.close()
    return judge(rollout, job.phases, job.contacts, job.goal, job.centre, job.friction), rollout


def variant_job(demo, parts: PartEmbedding, variant: np.ndarray, transfer, b: int, image_size: int = 0,
                friction: float = FRICTION, surface_faces: np.ndarray | None = None, cameras: tuple = CAMERAS,
                far_faces: np.ndarray | None = None) -> Job:
    """The job for variant b of `transfer` (the variant's points in metres; `parts`: the canonical
    object's convex parts embedded on its surface, `collision.embed_parts`). With image_size > 0 the
    `cameras` render every frame, and with `surface_faces` (triangles over the canonical's vertices,
    `mesh.fewer_faces`) they see the variant's surface through them, the far cameras through
    `far_faces` where given."""
    seen = image_size and surface_faces is not None
    surface = surface_of(variant, surface_faces) if seen else None
    far_surface = surface_of(variant, far_faces) if seen and far_faces is not None else None
    return Job(demo.fps, demo.phase, demo.phases, parts.carry(variant),
               transfer.start[b].detach().numpy(),
               transfer.goal[b].detach().numpy(), transfer.contacts[b].detach().numpy(),
               transfer.joints.q[b].detach().numpy(), transfer.fingers[b].detach().numpy(),
               (variant.min(0) + variant.max(0)) / 2, transfer.object_poses[b].detach().numpy(), image_size, friction,
               cameras, surface, far_surface)


def demo_carries_over(demo, job: Job) -> bool:
    """Whether the source demo's own commands, unchanged, pass the judge on a variant's job (its mapped
    contacts included): where they do, a policy that only replays the demonstration succeeds too."""
    q, fingers = demo.targets
    verdict, _ = run_job(replace(job, q=q, fingers=fingers))
    return verdict.success


def job_arrays(job: Job) -> dict:
    """What it takes to judge the job again (its timeline, object parts, start, goal, contacts, centre,
    friction) as arrays for an .npz file; `job_from_arrays` reads them back with a new path."""
    return {"fps": np.array(job.fps), "phase": job.phase, "phases": np.array(json.dumps(asdict(job.phases))),
            "parts_vertices": np.concatenate([v for v, _ in job.parts]), "parts_faces": np.concatenate([f for _, f in job.parts]),
            "parts_sizes": np.array([(len(v), len(f)) for v, f in job.parts]), "start": job.start, "goal": job.goal,
            "contacts": job.contacts, "centre": job.centre, "object_path": job.object_path, "friction": np.array(job.friction)}


def job_from_arrays(arrays, q: np.ndarray, fingers: np.ndarray, image_size: int = 0) -> Job:
    """The job saved by `job_arrays`, on the target path q (T, 7), fingers (T,)."""
    parts, v0, f0 = [], 0, 0
    for nv, nf in arrays["parts_sizes"]:
        parts.append((arrays["parts_vertices"][v0:v0 + nv], arrays["parts_faces"][f0:f0 + nf]))
        v0, f0 = v0 + nv, f0 + nf
    return Job(float(arrays["fps"]), arrays["phase"], Phases(**json.loads(str(arrays["phases"]))), parts,
               arrays["start"], arrays["goal"], arrays["contacts"], q, fingers, arrays["centre"], arrays["object_path"],
               image_size, float(arrays["friction"]))


def validate_variant(demo, parts: PartEmbedding, variant: np.ndarray, transfer, b: int, *, image_size: int = 0,
                     friction: float = FRICTION) -> tuple[Verdict, Rollout | None]:
    """Simulate variant b of `transfer` and judge it; variants whose transfer already failed (IK,
    collision) are not simulated and keep their cause."""
    cause = transfer.causes()[b]
    if cause is not None:
        return Verdict(False, cause, {}), None
    return run_job(variant_job(demo, parts, variant, transfer, b, image_size, friction))
