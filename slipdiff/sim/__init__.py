"""MuJoCo simulation: the scene built in code, convex collision parts, and replay of joint trajectories."""

from .collision import convex_parts
from .replay import Rollout, replay
from .scene import ObjectModel, Scene, build_scene

__all__ = ["convex_parts", "ObjectModel", "Scene", "build_scene", "Rollout", "replay"]
