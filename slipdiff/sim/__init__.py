"""MuJoCo simulation: the scene built in code, convex collision parts, and replay of joint trajectories.

Offscreen rendering uses EGL (Mesa's software renderer on machines without a GPU) unless MUJOCO_GL
says otherwise; it must be chosen before mujoco is imported. Mesa's software rasteriser draws in the
calling thread (LP_NUM_THREADS=0) unless that is set: a 128-pixel frame is too little work to share,
and its threads cost 20 % more CPU time for the same pixels (`benchmarks/episode_cost.py`).
"""

import os
import sys

# Mesa's EGL renderer loads an LLVM of its own; loading triton's (torch.compile's, which roma imports)
# into a process that has rendered crashes it (SIGSEGV: a worker that ran rollouts and then prepares an
# object). Imported first, both live together.
import torch._dynamo  # noqa: F401

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "0")

from .collision import convex_parts, embed_parts  # noqa: E402
from .replay import Rollout, replay  # noqa: E402
from .scene import ObjectModel, Scene, build_scene  # noqa: E402

__all__ = ["convex_parts", "embed_parts", "ObjectModel", "Scene", "build_scene", "Rollout", "replay"]
