"""Validate transferred demonstrations in MuJoCo: one rollout per variant, judged by the paper's criteria.

The variant's collision model is the canonical object's convex parts carried through the
correspondence (`carry_parts`), so no decomposition runs per variant. A `Job` holds plain arrays, so
rollouts can run in worker processes.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .collision import carry_parts
from .criteria import Verdict, judge
from .replay import Rollout, replay
from .scene import ObjectModel, build_scene


@dataclass
class Job:
    """One rollout to run: the object's parts (object frame, m), its start and goal, the intended
    contacts, the joint path (T, 7) and finger targets (T,)."""

    demo: object
    parts: list
    start: np.ndarray
    goal: np.ndarray
    contacts: np.ndarray
    q: np.ndarray
    fingers: np.ndarray
    centre: np.ndarray
    image_size: int = 0


def run_job(job: Job) -> tuple[Verdict, Rollout]:
    """Simulate and judge one job; image_size > 0 renders the front camera at every step."""
    scene = build_scene(ObjectModel(job.parts), job.start, image_size=max(job.image_size, 64))
    renderer = mujoco.Renderer(scene.model, job.image_size, job.image_size) if job.image_size else None
    try:
        rollout = replay(scene, job.q, job.fingers, fps=job.demo.fps, renderer=renderer)
    finally:
        if renderer is not None:
            renderer.close()
    return judge(rollout, job.demo.phases, job.contacts, job.goal, job.centre), rollout


def variant_job(demo, canonical: np.ndarray, faces: np.ndarray, parts, variant: np.ndarray, transfer, b: int,
                image_size: int = 0) -> Job:
    """The job for variant b of `transfer` (points of the canonical and the variant in metres)."""
    return Job(demo, carry_parts(parts, canonical, faces, variant), transfer.start[b].detach().numpy(),
               transfer.goal[b].detach().numpy(), transfer.contacts[b].detach().numpy(),
               transfer.joints.q[b].detach().numpy(), transfer.fingers[b].detach().numpy(),
               (variant.min(0) + variant.max(0)) / 2, image_size)


def validate_variant(demo, canonical: np.ndarray, faces: np.ndarray, parts, variant: np.ndarray, transfer, b: int,
                     *, image_size: int = 0) -> tuple[Verdict, Rollout | None]:
    """Simulate variant b of `transfer` and judge it; variants whose transfer already failed (IK,
    collision) are not simulated and keep their cause."""
    cause = transfer.causes()[b]
    if cause is not None:
        return Verdict(False, cause, {}), None
    return run_job(variant_job(demo, canonical, faces, parts, variant, transfer, b, image_size))
