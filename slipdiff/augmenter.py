"""An object's augmenter: what depends only on the canonical object is built once, and new shape
variants and transferred episodes come from parameters by a pure apply.

`Augmenter(mesh_or_name, category, demo)` holds the prepared mesh, its regions and role groups, the
category's preset as a parameter space (`slipdiff.presets.Preset`), the source demonstration and fixed
surface samples of the canonical mesh; solver factorisations are cached by handle set. It survives
pickling (a DataLoader worker gets a copy): the factorisations, which cannot be pickled, are left out
and rebuilt in each worker when first needed.

    aug = Augmenter("mug")
    params = aug.get_params(torch.Generator().manual_seed(0), 8)   # draw: family and values
    episodes = aug.episodes(params)                                # apply: the same params, the same episodes
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from .augment import Variant, solve_edit_sets
from .correspondence import map_points, placed, surface_samples
from .demo import Demo, cached_demo, object_points
from .devices import resolve_device
from .edits import EditSet
from .roles import name_regions, object_frame
from .errors import SlipdiffError
from .lerobot_io import pose_to_vector
from .mesh import Mesh
from .objects import CATEGORIES, builtin_names, load_object
from .presets import category_preset
from .quality import inverted_faces
from .regions import cached_regions
from .sim import convex_parts, embed_parts
from .sim.collision import PartEmbedding
from .sim.replay import actions_from_targets
from .sim.validate import gripping_frames, variant_job
from .transfer import check_collisions, solve_joints, transfer

POINTS = 256  # surface points of the object per frame in `observation.object_points`
# solver iterations on the fly: fewer than `slipdiff.deform.ITERATIONS` (a training step waits for the
# solve; on the mug's preset 30 end a median 2.6 %, at worst 26 %, of a variant's largest move away
# from the converged shape: ad-hoc measurement, 2026-12-17)
ITERATIONS = 30
CANONICAL = "canonical"  # the family name of the canonical shape itself


class Augmenter:
    """Shape variants and transferred episodes of one object, from parameters.

    source: a built-in name, a mesh file (at real size: its units inferred from its size and
    category unless given; up: the axis that points up in it, "z" by default) or a prepared `Mesh`; category: the preset's (a built-in's own by default);
    demo: the source demonstration (default: the scripted expert's, cached); reach: how many times
    the span of the preset's own points each range is (`Preset.widened`; 1, the default: the span);
    ranges: narrower value ranges than that, {"family.value" or "value": (lo, hi)}; points: object surface points per
    frame; stage2: "slipdiff" or "paper"; compile: torch.compile the solver's local step (a one-off
    compile of seconds per process, then about twice as fast); dtype: the solver's (float32 by default:
    training data, not gradients: on the mug the shapes differ from float64's by at most 3e-4 of the
    object's size, and the solve takes half the time); device: where the solver and the IK run ("auto",
    "cpu", "cuda"; see `slipdiff.devices`; the episodes come back on the CPU).
    """

    def __init__(self, source, category: str | None = None, demo: Demo | None = None, *, reach: float = 1.0,
                 ranges: dict | None = None,
                 points: int = POINTS, iterations: int = ITERATIONS, stage2: str = "slipdiff", compile: bool = False,
                 dtype: torch.dtype = torch.float32, units=None, size=None, up: str = "z", device="cpu"):
        self.mesh = _load(source, category, units, size, up)
        if self.mesh.category not in CATEGORIES:
            raise SlipdiffError(f"{self.mesh.name}: unknown category {self.mesh.category!r}; choose one of "
                                f"{', '.join(CATEGORIES)}")
        self.category = self.mesh.category
        self.regions = cached_regions(self.mesh)
        self.groups = name_regions(self.mesh, self.regions, self.category)
        self.frame = object_frame(self.mesh, self.groups, self.regions)
        self.space = category_preset(self.category, set(self.groups)).widened(reach).restricted(ranges or {})
        self.demo = demo if demo is not None else cached_demo(self.mesh)
        self.iterations, self.stage2, self.compile, self.dtype = iterations, stage2, compile, dtype
        self.device = resolve_device(device)
        self.sample_faces, self.sample_barycentric = surface_samples(self.mesh, points)
        self._solvers: dict = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_solvers"] = {}  # sparse factorisations do not pickle; each process rebuilds its own
        return state

    def get_params(self, generator: torch.Generator, count: int = 1) -> list[dict]:
        """`count` parameter sets drawn from the object's space: {"family": name, **values}."""
        return self.space.draw(generator, count)

    def variants(self, params: list[dict]) -> list[Variant]:
        """The shapes of `params` (a pure function of them: the same params give the same shapes);
        {"family": "canonical"} is the canonical shape itself."""
        edit_sets = [self.space.edit_set(p) for p in params if p["family"] != CANONICAL]
        solved = iter(solve_edit_sets(self.mesh, self.regions, self.groups, self.frame, edit_sets,
                                      iterations=self.iterations, score=False, compile=self.compile, solvers=self._solvers,
                                      dtype=self.dtype, device=self.device))
        out = []
        for p in params:
            if p["family"] == CANONICAL:
                identity = torch.eye(3, dtype=self.mesh.vertices.dtype).expand(self.mesh.num_vertices, 3, 3)
                out.append(Variant(EditSet(CANONICAL), self.mesh.vertices, identity, 0, 0.0, True))
            else:
                out.append(next(solved))
        for v in out:
            v.figures = {"inverted_faces": inverted_faces(self.mesh, v.vertices.detach())}
        return out

    def _transferred(self, params: list[dict]):
        variants = self.variants(params)
        V = torch.stack([v.vertices.detach() for v in variants])
        R = torch.stack([v.rotations.detach() for v in variants])
        moved = transfer(self.demo, self.mesh, V, R, stage2=self.stage2)
        moved.collision = check_collisions(self.demo, self.mesh, V, moved)
        solve_joints(self.demo, moved, device=self.device)
        metric = [object_points(self.mesh, v) for v in V]
        return variants, moved, metric

    @cached_property
    def collision_parts(self) -> PartEmbedding:
        """The object's convex parts embedded on its surface, for every variant's MuJoCo model."""
        canonical, faces = object_points(self.mesh), self.mesh.faces.numpy()
        return embed_parts(convex_parts(canonical, faces), canonical, faces)

    def local_points(self, metric: np.ndarray) -> np.ndarray:
        """(P, 3) the object's surface samples on a shape with vertices `metric` (object frame, m)."""
        return map_points(torch.as_tensor(metric)[None], self.mesh.faces, self.sample_faces,
                          self.sample_barycentric)[0].numpy()

    def episodes(self, params: list[dict]) -> list[dict]:
        """Transferred episodes on the shapes of `params` (Stage 1, Stage 2, IK; no simulation).

        Each is a dict of tensors with LeRobot's frame keys (T frames): observation.state (T, 9) (the
        planned joints; the fingers stop at the object while they grip it), action (T, 9) (the next
        frame's targets), observation.object_pose (T, 7), observation.object_points (T, P, 3) (the
        variant's surface points, in the robot base frame, the same surface points in every frame
        and on every variant), and `params`, `edit_set` and `verdict` (the pre-simulation checks:
        ik, collision, friction cone, a folded shape; ok when all pass) and `grasp` (what Stage 2
        did to the grasp).
        """
        variants, moved, metric = self._transferred(params)
        causes = moved.causes()
        gripping = gripping_frames(self.demo.phase)
        out = []
        for b, v in enumerate(variants):
            q = moved.joints.q[b].detach().numpy()
            fingers = moved.fingers[b].detach().numpy()
            held = np.where(gripping, np.maximum(fingers, float(moved.width[b]) / 2), fingers)
            state = np.concatenate([q, np.repeat(held[:, None], 2, 1)], 1)
            poses = moved.object_poses[b].detach().numpy()
            world = placed(self.local_points(metric[b]), poses)
            verdict = {"ik": causes[b] != "ik", "collision": causes[b] != "collision",
                       "cone": not bool(moved.curvature_change[b]), "shape": v.figures["inverted_faces"] == 0}
            verdict["ok"] = all(verdict.values())
            out.append({"observation.state": torch.as_tensor(state, dtype=torch.float32),
                        "action": torch.as_tensor(actions_from_targets(q, fingers), dtype=torch.float32),
                        "observation.object_pose": torch.as_tensor(pose_to_vector(poses), dtype=torch.float32),
                        "observation.object_points": torch.as_tensor(world, dtype=torch.float32),
                        "params": params[b], "edit_set": v.edit_set.name, "grasp": moved.grasp_changes[b],
                        "verdict": verdict})
        return out

    def jobs(self, params: list[dict]) -> list[tuple]:
        """For each shape of `params`: the MuJoCo job of its transferred demo (`sim.validate.Job`: run
        it to validate the episode, or give its object to a policy) and the object's surface samples
        in the object frame (P, 3), or None where the pre-simulation checks failed."""
        variants, moved, metric = self._transferred(params)
        out = []
        for b, (v, cause) in enumerate(zip(variants, moved.causes())):
            if cause is not None or v.figures["inverted_faces"]:
                out.append(None)
                continue
            out.append((variant_job(self.demo, self.collision_parts, metric[b], moved, b), self.local_points(metric[b])))
        return out


def _load(source, category: str | None, units, size, up) -> Mesh:
    """A mesh at real size: a prepared Mesh as it is, a built-in by name, a file with its scale set."""
    from .pipeline import ready_for_the_table

    if isinstance(source, Mesh):
        mesh = source
        if category:
            mesh.category = category
        return mesh
    if isinstance(source, str) and source in builtin_names():
        mesh = load_object(source)
        if category and category != mesh.category:
            mesh.category = category
        return mesh
    path = Path(source)
    mesh = load_object(path)
    mesh.category = category
    if category is None:
        raise SlipdiffError(f"{path.name}: a mesh file needs its category (one of {', '.join(CATEGORIES)})")
    mesh, _ = ready_for_the_table(mesh, units, size, up)
    return mesh
