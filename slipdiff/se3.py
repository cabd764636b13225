"""Rigid transforms as (..., 4, 4) torch tensors: compose, invert, exp/log and the geodesic between two poses,
and the smallest turn of one direction onto another.

SO(3) maps come from roma (robust near 0 and pi, differentiable); this module adds the SE(3) part (the
left Jacobian V that couples rotation and translation), so a geodesic is T0 exp(s log(T0^-1 T1)).
"""

from __future__ import annotations

import roma
import torch

# Below this rotation angle the series expansions of V and V^-1 are used.
_SMALL_ANGLE = 1e-4


def make(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) transform."""
    shape = torch.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    T = torch.zeros(*shape, 4, 4, dtype=rotation.dtype, device=rotation.device)
    T[..., :3, :3] = rotation
    T[..., :3, 3] = translation
    T[..., 3, 3] = 1.0
    return T


def translation(t: torch.Tensor) -> torch.Tensor:
    """A pure translation (..., 4, 4) from (..., 3)."""
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(*t.shape[:-1], 3, 3)
    return make(eye, t)


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (..., 4, 4) transforms to (..., P, 3) points."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def _skew(w: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([zero, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], zero, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], zero], -1),
    ], -2)


def _v_coefficients(theta: torch.Tensor):
    """b = (1 - cos t) / t^2 and c = (t - sin t) / t^3, with their series near 0."""
    small = theta < _SMALL_ANGLE
    t = torch.where(small, torch.ones_like(theta), theta)
    b = torch.where(small, 0.5 - theta ** 2 / 24, (1 - torch.cos(t)) / t ** 2)
    c = torch.where(small, 1 / 6 - theta ** 2 / 120, (t - torch.sin(t)) / t ** 3)
    return b, c


def exp(xi: torch.Tensor) -> torch.Tensor:
    """Twist (..., 6) = (rotation vector, translation part) -> transform (..., 4, 4)."""
    w, u = xi[..., :3], xi[..., 3:]
    theta = w.norm(dim=-1)
    b, c = _v_coefficients(theta)
    W = _skew(w)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    V = eye + b[..., None, None] * W + c[..., None, None] * (W @ W)
    return make(roma.rotvec_to_rotmat(w), (V @ u[..., None])[..., 0])


def log(T: torch.Tensor) -> torch.Tensor:
    """Transform (..., 4, 4) -> twist (..., 6), the inverse of `exp` (rotation angle below pi)."""
    w = roma.rotmat_to_rotvec(T[..., :3, :3])
    theta = w.norm(dim=-1)
    small = theta < _SMALL_ANGLE
    t = torch.where(small, torch.ones_like(theta), theta)
    # V^-1 = I - W/2 + d W^2 with d = (1 - t sin t / (2 (1 - cos t))) / t^2.
    d = torch.where(small, 1 / 12 + theta ** 2 / 720,
                    (1 - t * torch.sin(t) / (2 * (1 - torch.cos(t)))) / t ** 2)
    W = _skew(w)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V_inv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    return torch.cat([w, (V_inv @ T[..., :3, 3:4])[..., 0]], -1)


def geodesic(start: torch.Tensor, goal: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Poses along the unit-speed SE(3) geodesic from `start` (..., 4, 4) to `goal` at s in [0, 1].

    s: (S,) -> result (..., S, 4, 4): start exp(s log(start^-1 goal)).
    """
    xi = log(inverse(start) @ goal)
    return start[..., None, :, :] @ exp(xi[..., None, :] * s[:, None])


def pose_error(current: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """6-vector (position error, rotation error as a world-frame rotation vector), target minus current."""
    dR = target[..., :3, :3] @ current[..., :3, :3].transpose(-1, -2)
    return torch.cat([target[..., :3, 3] - current[..., :3, 3], roma.rotmat_to_rotvec(dR)], -1)


def turn_onto(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation (3, 3) that turns the unit vector `a` onto the unit vector `b`: about their
    cross product; where they are opposite, half a turn about the axis across `a` nearest to x."""
    axis = torch.linalg.cross(a, b)
    s, c = axis.norm(), a @ b
    if s > 1e-9:
        return roma.rotvec_to_rotmat(axis / s * torch.atan2(s, c))
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    if c > 0:
        return eye
    across = max((e - (e @ a) * a for e in eye[:2]), key=lambda v: float(v.norm()))
    return roma.rotvec_to_rotmat(across / across.norm() * torch.pi)
