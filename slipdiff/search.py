"""Gradient-based shape search: the point of an object's parameter space whose shape best matches a
target, found by L-BFGS through the solver (its gradients are those of the converged shape).

    aug = Augmenter("hex_nut")
    fit = fit_shape(aug, target)        # target: (M, 3) surface points in the object's frame, metres
    fit.params                          # {"family": ..., **values}: aug.variants([fit.params]) makes it for training

Each family of the object's preset is fitted from the middle of its ranges, its values kept inside
them (a sigmoid of free numbers), to the mean squared distance of the target points to the variant's
surface (`_distance`); the family that fits best wins. The target must be aligned with the
canonical object (slipdiff does not register it): its points in the canonical's object frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import trimesh
from tqdm import tqdm

from .augment import solve_edit_sets
from .augmenter import Augmenter
from .demo import metres_per_unit
from .errors import SlipdiffError
from .quality import inverted_faces

ITERATIONS, TOL = 600, 1e-6  # converged well past the default (1e-5): the line search needs consistent values and slopes


@dataclass
class ShapeFit:
    params: dict  # {"family": name, **values}
    distance: float  # root-mean-square distance between the fitted shape and the target (`_distance`), metres
    vertices: torch.Tensor  # (N, 3) the fitted variant (unit frame, the canonical's vertex order)
    inverted_faces: int  # of the fitted variant: 0 for a sound shape
    history: list[float] = field(default_factory=list)  # the distance at each evaluation
    by_family: dict = field(default_factory=dict)  # {family: distance}: how well each family fitted


def fit_shape(aug: Augmenter, target, *, families: list[str] | None = None, steps: int = 40,
              progress: bool = False) -> ShapeFit:
    """The parameters of `aug`'s space whose shape is nearest the target points (M, 3), object frame,
    metres. families: the ones to try (default all); steps: evaluations at most per family (each a
    solve and its adjoint; the nut's bore scale took 27, 20 stopped it 1e-3 short); progress: a
    progress bar over the families."""
    target = torch.as_tensor(target, dtype=torch.float64)
    if target.ndim != 2 or target.shape[1] != 3 or len(target) == 0:
        raise SlipdiffError(f"the target must be surface points (M, 3), not of shape {tuple(target.shape)}")
    names = families or list(aug.space.families)
    unknown = [n for n in names if n not in aug.space.families]
    if unknown:
        raise SlipdiffError(f"{aug.mesh.name}: no family {', '.join(unknown)}; it has {', '.join(aug.space.families)}")
    solvers: dict = {}
    fits = [_fit_family(aug, name, target, steps, solvers)
            for name in tqdm(names, desc=f"fitting {aug.mesh.name}", unit="family", disable=not progress)]
    best = min(fits, key=lambda f: f.distance)
    best.by_family = {f.params["family"]: f.distance for f in fits}
    return best


def _fit_family(aug: Augmenter, name: str, target: torch.Tensor, steps: int, solvers: dict) -> ShapeFit:
    ranges = aug.space.families[name].ranges
    lo = torch.tensor([r[0] for r in ranges.values()], dtype=torch.float64)
    hi = torch.tensor([r[1] for r in ranges.values()], dtype=torch.float64)
    free = torch.zeros(len(ranges), dtype=torch.float64, requires_grad=True)  # the middle of every range
    history: list[float] = []

    def shape(values: torch.Tensor) -> torch.Tensor:
        edit_set = aug.space.edit_set({"family": name, **dict(zip(ranges, values.unbind()))})
        return solve_edit_sets(aug.mesh, aug.regions, aug.groups, aug.frame, [edit_set], iterations=ITERATIONS,
                               tol=TOL, score=False, solvers=solvers)[0].vertices

    def loss() -> torch.Tensor:
        vertices = shape(lo + (hi - lo) * torch.sigmoid(free))
        return _distance(aug, vertices, target)

    if len(ranges):
        search = torch.optim.LBFGS([free], max_iter=steps, max_eval=steps, line_search_fn="strong_wolfe",
                                   tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            search.zero_grad()
            value = loss()
            value.backward()
            history.append(float(value.detach()) ** 0.5)
            return value

        search.step(closure)
    with torch.no_grad():
        values = lo + (hi - lo) * torch.sigmoid(free)
        vertices = shape(values)
        distance = float(_distance(aug, vertices, target)) ** 0.5
    params = {"family": name, **{k: round(float(v), 6) for k, v in zip(ranges, values)}}
    return ShapeFit(params, distance, vertices, inverted_faces(aug.mesh, vertices), history)


def _distance(aug: Augmenter, vertices: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared distance of the target points to the variant's surface: each to its closest point,
    found by trimesh and rebuilt from that face's corners, so the gradient is the distance's own. One
    way, as a model is fitted to a scan that may see part of the object; the other way too, or to the
    nearest of fixed surface samples (a Chamfer distance), favoured shapes on which the samples stay
    dense (the nut's height came out 0.2 to 0.5 % short with 2,048 target points)."""
    metric = aug.mesh.to_input_units(vertices) * metres_per_unit(aug.mesh)
    surface = trimesh.Trimesh(metric.detach().numpy(), aug.mesh.faces.numpy(), process=False)
    closest, _, face = trimesh.proximity.closest_point(surface, target.numpy())
    weights = trimesh.triangles.points_to_barycentric(surface.triangles[face], closest)
    corners = metric[aug.mesh.faces[torch.as_tensor(face)]]  # (M, 3, 3)
    on_surface = (corners * torch.as_tensor(weights, dtype=metric.dtype)[..., None]).sum(dim=1)
    return (target - on_surface).square().sum(dim=1).mean()
