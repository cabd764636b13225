"""Primitive fits in torch: plane (PCA), sphere and the paper's Eq. 1 cylinder fit (Newton's method).

The cylinder fit minimises over (c, a, r, h)

    sum_p [ (|(p - c)_perp| - r)^2 + max(0, |(p - c) . a| - h/2)^2 ] + lam |c - c_m|^2 + lam_h h^2

the first term being the orthogonal distance of p to the side of Cyl(c, a, r, h), the second its
distance beyond the caps, so that h becomes the axial extent of the region (the tiny lam_h picks the
tightest such h). lam |c - c_m|^2 is the paper's centre-of-mass regulariser. The axis lives on the sphere:
each Newton step moves it in the tangent plane and renormalises. Iteration stops when the gradient
norm is below `tol` (1e-5, as in the paper).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .errors import FitError


@dataclass
class PlaneFit:
    point: torch.Tensor  # (3,) centroid
    normal: torch.Tensor  # (3,) unit
    rms: float  # RMS distance of the points to the plane


@dataclass
class CylinderFit:
    center: torch.Tensor  # (3,) mid-point of the axis segment
    axis: torch.Tensor  # (3,) unit
    radius: float
    height: float
    rms: float  # RMS radial distance of the points to the side
    iterations: int
    converged: bool


@dataclass
class SphereFit:
    center: torch.Tensor
    radius: float
    rms: float
    iterations: int
    converged: bool


@dataclass
class NewtonResult:
    x: torch.Tensor
    iterations: int
    grad_norm: float
    converged: bool


Derivatives = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def newton(
    energy: Callable[[torch.Tensor], torch.Tensor],
    derivatives: Derivatives,
    x0: torch.Tensor,
    *,
    tol: float = 1e-5,
    max_iter: int = 100,
    retract: Callable[[torch.Tensor], tuple[Callable, Derivatives, torch.Tensor]] | None = None,
) -> NewtonResult:
    """Damped Newton's method with exact Hessians; stops when |grad| < tol.

    derivatives(x) gives the gradient and Hessian of `energy` at x (in closed form: autograd's
    Hessians cost milliseconds each on these few parameters, most of a variant's scoring and of the
    region detection). retract, if given, re-parameterises after each accepted step: it takes the new
    x and returns a new (energy, derivatives, x) (used to keep the cylinder axis on the unit sphere).
    """
    x = x0.detach().clone()
    if max_iter == 0:  # closed-form start only
        return NewtonResult(x, 0, float("nan"), False)
    damping = 1e-8
    g, H = derivatives(x)
    for it in range(max_iter + 1):
        gnorm = float(g.norm())
        if gnorm < tol:
            return NewtonResult(x, it, gnorm, True)
        if it == max_iter:
            break
        e0 = float(energy(x))
        eye = torch.eye(len(x), dtype=x.dtype)
        while True:
            try:
                step = torch.linalg.solve(H + damping * eye, g)
            except RuntimeError:
                step = None
            if step is not None and torch.isfinite(step).all() and float(energy(x - step)) <= e0:
                damping = max(damping / 10, 1e-12)
                break
            damping *= 10
            if damping > 1e8:
                return NewtonResult(x, it, gnorm, False)
        x = x - step
        if retract is not None:
            energy, derivatives, x = retract(x)
        g, H = derivatives(x)
    return NewtonResult(x, max_iter, float(g.norm()), False)


def fit_plane(points: torch.Tensor) -> PlaneFit:
    """Least-squares plane through points (N, 3)."""
    _check(points, 3, "plane")
    centre = points.mean(dim=0)
    _, _, vh = torch.linalg.svd(points - centre, full_matrices=False)
    normal = vh[-1]
    rms = float(((points - centre) @ normal).pow(2).mean().sqrt())
    return PlaneFit(centre, normal, rms)


def fit_sphere(points: torch.Tensor, *, tol: float = 1e-5, max_iter: int = 50) -> SphereFit:
    """Sphere through points (N, 3): algebraic start, then Newton on the squared orthogonal distance."""
    _check(points, 4, "sphere")
    c0, r0 = algebraic_sphere(points, robust=True)

    res = newton(_sphere_energy(points), _sphere_derivatives(points), torch.cat([c0, r0[None]]), tol=tol, max_iter=max_iter)
    c, r = res.x[:3], float(res.x[3])
    rms = float(((points - c).norm(dim=1) - r).pow(2).mean().sqrt())
    return SphereFit(c, abs(r), rms, res.iterations, res.converged)


def _sphere_energy(points: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """The sum of squared distances (|p - c| - r)^2 at x = (c, r)."""
    return lambda x: ((points - x[:3]).norm(dim=1) - x[3]).pow(2).sum()


def _sphere_derivatives(points: torch.Tensor) -> Derivatives:
    """Gradient and Hessian of the sphere energy sum (|p - c| - r)^2 at x = (c, r)."""
    eye = torch.eye(3, dtype=points.dtype)

    def derivatives(x):
        d = points - x[:3]
        rho = d.norm(dim=1).clamp_min(1e-300)
        n, e = d / rho[:, None], rho - x[3]
        jac = torch.cat([-n, -torch.ones_like(rho)[:, None]], 1)  # d(rho - r) / d(c, r)
        hessian = 2 * jac.T @ jac
        bend = e / rho  # the curvature of |p - c| in c, weighted by each point's residual
        hessian[:3, :3] += 2 * (bend.sum() * eye - (n * bend[:, None]).T @ n)
        return 2 * jac.T @ e, hessian

    return derivatives


def fit_cylinder(
    points: torch.Tensor,
    normals: torch.Tensor | None = None,
    *,
    center_prior: torch.Tensor | None = None,
    lam: float = 1e-4,
    lam_h: float = 1e-6,
    tol: float = 1e-5,
    max_iter: int = 100,
) -> CylinderFit:
    """Fit Cyl(c, a, r, h) to points (N, 3) by the paper's Eq. 1 and Newton's method.

    normals (N, 3), when given, initialise the axis robustly: the side's normals are all
    perpendicular to it, so it is the direction of least normal variance. Without normals each
    principal direction of the points is tried. center_prior is c_m of Eq. 1 (the object's centre of
    mass); by default the points' centroid.
    """
    _check(points, 5, "cylinder")
    points = points.to(torch.float64)
    c_m = points.mean(dim=0) if center_prior is None else center_prior.to(points)
    if normals is not None:
        _, vecs = torch.linalg.eigh(normals.to(points).T @ normals.to(points))
        axes = [vecs[:, 0]]
    else:
        _, _, vh = torch.linalg.svd(points - points.mean(dim=0), full_matrices=False)
        axes = list(vh)
    fits = [_newton_cylinder(points, axis, c_m, lam, lam_h, tol, max_iter) for axis in axes]
    return min(fits, key=lambda f: f[1]())[0] if len(fits) > 1 else fits[0][0]


def _newton_cylinder(points, axis0, c_m, lam, lam_h, tol, max_iter):
    centre0, radius0, height0 = _circle_start(points, axis0)

    def make(a0):
        basis = tangent_basis(a0)
        return (_cylinder_energy(points, a0, basis, c_m, lam, lam_h), _cylinder_derivatives(points, a0, basis, c_m, lam, lam_h),
                basis)

    energy, derivatives, basis = make(axis0)
    state = {"a0": axis0, "basis": basis}

    def retract(x):
        a = state["a0"] + state["basis"] @ x[3:5]
        a = a / a.norm()
        new_energy, new_derivatives, state["basis"] = make(a)
        state["a0"] = a
        return new_energy, new_derivatives, torch.cat([x[:3], x.new_zeros(2), x[5:]])

    x0 = torch.cat([centre0, points.new_zeros(2), radius0[None], height0[None]])
    res = newton(energy, derivatives, x0, tol=tol, max_iter=max_iter, retract=retract)
    energy_value = lambda: float(make(state["a0"])[0](res.x))  # noqa: E731 (only needed to rank starts)
    a = state["a0"]
    c = res.x[:3]
    d = points - c
    z = d @ a
    rho = (d - z[:, None] * a).norm(dim=1)
    r = float(res.x[5])
    rms = float((rho - r).pow(2).mean().sqrt())
    # Report the centre at the middle of the axial extent and the exact extent as height.
    lo, hi = float(z.min()), float(z.max())
    fit = CylinderFit(c + a * (lo + hi) / 2, a, abs(r), hi - lo, rms, res.iterations, res.converged)
    return fit, energy_value


def _cylinder_energy(points, a0, basis, c_m, lam, lam_h) -> Callable[[torch.Tensor], torch.Tensor]:
    """Eq. 1 at x = (c, t, r, h), the axis a0 + B t normalised (B: the tangent basis at a0)."""

    def energy(x):
        c, a = x[:3], a0 + basis @ x[3:5]
        a = a / a.norm()
        d = points - c
        z = d @ a
        rho = (d - z[:, None] * a).norm(dim=1)
        side = (rho - x[5]).pow(2).sum()
        caps = torch.relu(z.abs() - x[6] / 2).pow(2).sum()
        return side + caps + lam * (c - c_m).pow(2).sum() + lam_h * x[6].pow(2)

    return energy


def _cylinder_derivatives(points, a0, basis, c_m, lam, lam_h) -> Derivatives:
    """Gradient and Hessian of the cylinder energy at x = (c, t, r, h) with t = 0, the axis a0 itself,
    where Newton evaluates them (`retract` moves a0 and sets t back to 0 after each step). With d = p - c,
    z = d . a and rho = |d - z a| = sqrt(q), q = |d|^2 - z^2, over u = (c, t): dz = (-a, B^T d),
    d2z = -B in the (c, t) blocks and -z I in (t, t) (a(t) = (a0 + B t) / sqrt(1 + |t|^2)), and rho's
    derivatives follow from q's by the chain rule."""
    n = len(points)
    cross = torch.zeros(5, 5, dtype=points.dtype)  # d2z without its -z I in the (t, t) block
    cross[:3, 3:], cross[3:, :3] = -basis, -basis.T
    tt = torch.diag(torch.tensor([0.0, 0, 0, 1, 1], dtype=points.dtype))
    cc = torch.diag(torch.tensor([2.0, 2, 2, 0, 0], dtype=points.dtype))  # d2 |d|^2

    def second_z(w, z):
        """The sum over points of w d2z."""
        return w.sum() * cross - (w * z).sum() * tt

    def derivatives(x):
        if x[3:5].any():
            raise ValueError("the cylinder's derivatives are those at t = 0")
        c, r, h = x[:3], x[5], x[6]
        d = points - c
        z = d @ a0
        rho = (d - z[:, None] * a0).norm(dim=1).clamp_min(1e-300)
        dz = torch.cat([-a0.expand(n, 3), d @ basis], 1)
        dq = torch.cat([-2 * d, d.new_zeros(n, 2)], 1) - 2 * z[:, None] * dz
        drho = dq / (2 * rho[:, None])
        e = rho - r
        g, H = x.new_zeros(7), x.new_zeros(7, 7)
        # the side: sum (rho - r)^2, with sum e d2rho = sum b d2q - sum e / (4 rho^3) dq dq^T, b = e / (2 rho)
        b = e / (2 * rho)
        g[:5], g[5] = 2 * drho.T @ e, -2 * e.sum()
        H[:5, :5] = 2 * drho.T @ drho + 2 * (b.sum() * cc - 2 * (dz * b[:, None]).T @ dz - 2 * second_z(b * z, z)
                                            - (dq * (e / (4 * rho**3))[:, None]).T @ dq)
        H[:5, 5] = H[5, :5] = -2 * drho.sum(0)
        H[5, 5] = 2 * n
        # the caps: sum relu(|z| - h/2)^2 over the points beyond them
        k = z.abs() - h / 2
        out = k > 0
        sign, k, dzo = torch.sign(z[out]), k[out], dz[out]
        g[:5] += 2 * (dzo * (sign * k)[:, None]).sum(0)
        g[6] = -k.sum()
        H[:5, :5] += 2 * dzo.T @ dzo + 2 * second_z(sign * k, z[out])
        H[:5, 6] = H[6, :5] = -(dzo * sign[:, None]).sum(0)
        H[6, 6] = out.sum() / 2
        # the priors
        g[:3] += 2 * lam * (c - c_m)
        H[:3, :3] += 2 * lam * torch.eye(3, dtype=x.dtype)
        g[6] += 2 * lam_h * h
        H[6, 6] += 2 * lam_h
        return g, H

    return derivatives


def algebraic_sphere(points: torch.Tensor, *, robust: bool = False,
                     weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre (..., d) and radius (...) of the algebraic least-squares circle (d = 2) or sphere (d = 3)
    through points (..., n, d): |p - c|^2 = r^2 as a linear system. robust: solved by an orthogonal
    factorisation, which also answers (minimum norm) for points on a line, as a fit's first guess at
    an axis may leave them; else by the normal equations, batched, fast and differentiable, for the
    solver's projections onto regions that are cylinders and spheres. weights (n,): of each point's
    equation (default 1)."""
    A = torch.cat([2 * points, torch.ones_like(points[..., :1])], dim=-1)
    b = points.pow(2).sum(-1, keepdim=True)
    if weights is not None:
        root = weights.sqrt()[:, None]
        A, b = A * root, b * root
    if robust:
        sol = torch.linalg.lstsq(A, b).solution[..., 0]
    else:
        At = A.transpose(-1, -2)
        sol = torch.linalg.solve(At @ A, At @ b)[..., 0]
    c = sol[..., :-1]
    return c, torch.sqrt(torch.clamp(sol[..., -1] + c.pow(2).sum(-1), min=1e-18))


def _circle_start(points, axis):
    """Centre, radius and height of an algebraic circle fit in the plane perpendicular to `axis`."""
    u = tangent_basis(axis)
    c, r = algebraic_sphere(points @ u, robust=True)
    z = points @ axis
    centre = u @ c + axis * (z.max() + z.min()) / 2
    return centre, r, z.max() - z.min()


def tangent_basis(a: torch.Tensor) -> torch.Tensor:
    """A (3, 2) orthonormal basis of the plane perpendicular to the unit vector a."""
    helper = torch.zeros_like(a)
    helper[int(torch.argmin(a.abs()))] = 1.0
    u = torch.linalg.cross(a, helper)
    u = u / u.norm()
    v = torch.linalg.cross(a, u)
    return torch.stack([u, v], dim=1)


def _check(points: torch.Tensor, minimum: int, what: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise FitError(f"{what} fit needs points of shape (N, 3), got {tuple(points.shape)}")
    if points.shape[0] < minimum:
        raise FitError(f"{what} fit needs at least {minimum} points, got {points.shape[0]}")
    if not torch.isfinite(points).all():
        raise FitError(f"{what} fit got NaN or infinite points")
