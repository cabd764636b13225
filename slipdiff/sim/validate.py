"""Validate transferred demonstrations in MuJoCo: one rollout per variant, judged by the paper's criteria.

The variant's collision model is the canonical object's convex parts carried through the
correspondence (`carry_parts`), so no decomposition runs per variant.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .collision import carry_parts
from .criteria import Verdict, judge
from .replay import Rollout, replay
from .scene import ObjectModel, build_scene


def validate_variant(demo, canonical: np.ndarray, faces: np.ndarray, parts, variant: np.ndarray, transfer, b: int,
                     *, image_size: int = 0) -> tuple[Verdict, Rollout | None]:
    """Simulate variant b of `transfer` (points in metres, object frame) and judge it.

    Variants whose transfer already failed (IK, collision) are not simulated; their cause stands.
    image_size > 0 renders the front camera at every step into the rollout.
    """
    cause = transfer.causes()[b]
    if cause is not None:
        return Verdict(False, cause, {}), None
    scene = build_scene(ObjectModel(carry_parts(parts, canonical, faces, variant)), transfer.start[b].detach().numpy(),
                        image_size=max(image_size, 64))
    renderer = mujoco.Renderer(scene.model, image_size, image_size) if image_size else None
    try:
        rollout = replay(scene, transfer.joints.q[b].detach().numpy(), transfer.fingers[b].detach().numpy(),
                         fps=demo.fps, renderer=renderer)
    finally:
        if renderer is not None:
            renderer.close()
    centre = (variant.min(0) + variant.max(0)) / 2
    verdict = judge(rollout, demo.phases, transfer.contacts[b].detach().numpy(), transfer.goal[b].detach().numpy(), centre)
    return verdict, rollout
