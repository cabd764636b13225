"""Batched, differentiable inverse kinematics for the Panda's tool-centre frame.

Levenberg-Marquardt on the geometric Jacobian from pytorch-kinematics, one Jacobian evaluation per
iteration, joint limits kept by projection, a damping per target that adapts to progress, and random
restarts for the targets that did not converge. Converged targets leave the batch, so the cost
follows the hard ones. The result is differentiable with respect to the target poses by implicit
differentiation: at a solution the pose error is zero, so dq/dT = J^+ de/dT with the joints that
sit at a limit held fixed (one extra Jacobian, no backpropagation through the iterations).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import se3
from .robot import Panda

POSITION_TOL = 1e-3  # m
ROTATION_TOL = 1e-2  # rad
# Rotation errors are weighted so that the two tolerances weigh the same (m per rad).
ROTATION_WEIGHT = POSITION_TOL / ROTATION_TOL
MAX_STEP = 1.0  # rad, the largest joint-space step of one iteration
RESTART_SEEDS = 8  # random seeds tried at once for each target still unsolved


@dataclass
class IKResult:
    q: torch.Tensor  # (..., 7)
    converged: torch.Tensor  # (...,) bool: within both tolerances and the joint limits
    position_error: torch.Tensor  # (...,) m
    rotation_error: torch.Tensor  # (...,) rad
    evaluations: int  # Jacobian evaluations (configurations) spent on the whole batch


def _weighted(e: torch.Tensor) -> torch.Tensor:
    return torch.cat([e[..., :3], ROTATION_WEIGHT * e[..., 3:]], -1)


def _lm_step(J: torch.Tensor, e: torch.Tensor, damping: torch.Tensor) -> torch.Tensor:
    """dq = J^T (J J^T + damping I)^-1 e on the weighted rows."""
    Jw = torch.cat([J[:, :3], ROTATION_WEIGHT * J[:, 3:]], 1)
    A = Jw @ Jw.transpose(1, 2)
    A = A + damping[:, None, None] * torch.eye(6, dtype=J.dtype, device=J.device)
    return (Jw.transpose(1, 2) @ torch.linalg.solve(A, _weighted(e)[..., None]))[..., 0]


def _limited_step(panda: Panda, J, e, damping, q) -> torch.Tensor:
    """An LM step in which joints that would cross a limit are held and the others take over."""
    step = _lm_step(J, e, damping)
    blocked = ((q + step > panda.upper) & (step > 0)) | ((q + step < panda.lower) & (step < 0))
    step = _lm_step(J * ~blocked[:, None, :], e, damping)
    return step * torch.clamp(MAX_STEP / step.norm(dim=-1, keepdim=True), max=1.0)


def _errors(e: torch.Tensor):
    return e[..., :3].norm(dim=-1), e[..., 3:].norm(dim=-1)


def _solve_batch(panda: Panda, targets, q, iterations, pos_tol, rot_tol):
    """LM from `q` (B, 7) towards `targets` (B, 4, 4); returns q, the final errors and the work done."""
    J, pose = panda.jacobian(q)
    e = se3.pose_error(pose, targets)
    cost = _weighted(e).norm(dim=-1)
    damping = torch.full_like(cost, 1e-2)
    active = torch.arange(q.shape[0], device=q.device)
    spent = 0
    for _ in range(iterations):
        pe, re = _errors(e[active])
        active = active[(pe > pos_tol) | (re > rot_tol)]
        if active.numel() == 0:
            break
        trial = q[active] + _limited_step(panda, J[active], e[active], damping[active], q[active])
        trial = torch.minimum(torch.maximum(trial, panda.lower), panda.upper)
        J_t, pose_t = panda.jacobian(trial)
        spent += active.numel()
        e_t = se3.pose_error(pose_t, targets[active])
        cost_t = _weighted(e_t).norm(dim=-1)
        better = cost_t < cost[active]
        take = active[better]
        q[take], J[take], e[take], cost[take] = trial[better], J_t[better], e_t[better], cost_t[better]
        damping[active] = torch.where(better, damping[active] * 0.5, damping[active] * 2.0).clamp(1e-8, 1e3)
    pe, re = _errors(e)
    return q, pe, re, spent


class _ImplicitIK(torch.autograd.Function):
    """q = q*(targets): forward hands back the solved q; backward applies dq = J^+ de at the solution."""

    @staticmethod
    def forward(ctx, targets, q, jacobian, free, current):
        ctx.save_for_backward(targets, jacobian, free, current)
        return q.clone()

    @staticmethod
    def backward(ctx, grad_q):
        targets, J, free, current = ctx.saved_tensors
        Jf = J * free[:, None, :]  # joints at a limit stay there
        # dq = Jf^T (Jf Jf^T)^-1 de, so dL/de = (Jf Jf^T)^-1 Jf dL/dq.
        A = Jf @ Jf.transpose(1, 2) + 1e-12 * torch.eye(6, dtype=J.dtype, device=J.device)
        g_e = torch.linalg.solve(A, Jf @ grad_q[..., None])[..., 0]
        with torch.enable_grad():
            t = targets.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(se3.pose_error(current, t), t, g_e)
        return grad, None, None, None, None


def solve_ik(panda: Panda, targets: torch.Tensor, q0: torch.Tensor | None = None, *, iterations: int = 12,
             restarts: int = 10, pos_tol: float = POSITION_TOL, rot_tol: float = ROTATION_TOL,
             generator: torch.Generator | None = None) -> IKResult:
    """Joint angles (..., 7) that put the TCP at `targets` (..., 4, 4).

    q0: seeds (..., 7) (default: the home configuration), e.g. the previous time step of a path.
    Targets still unsolved after `iterations` get up to `restarts` fresh random seeds.
    Differentiable with respect to `targets` (implicit function theorem at the solution).
    """
    shape = targets.shape[:-2]
    T = targets.reshape(-1, 4, 4).to(panda.dtype)
    B = T.shape[0]
    if q0 is None:  # home, turned towards the target
        q = panda.home.expand(B, 7).clone()
        q[:, 0] = torch.atan2(T[:, 1, 3], T[:, 0, 3]).detach().clamp(panda.lower[0], panda.upper[0])
    else:
        q = torch.minimum(torch.maximum(q0.reshape(-1, 7).to(panda.dtype), panda.lower), panda.upper).clone()
    with torch.no_grad():
        Td = T.detach()
        q, pe, re, spent = _solve_batch(panda, Td, q, iterations, pos_tol, rot_tol)
        for _ in range(restarts):
            bad = ((pe > pos_tol) | (re > rot_tol)).nonzero()[:, 0]
            if bad.numel() == 0:
                break
            seeds = panda.random_configurations(bad.numel() * RESTART_SEEDS, generator)
            q_b, pe_b, re_b, s = _solve_batch(panda, Td[bad].repeat(RESTART_SEEDS, 1, 1), seeds, iterations,
                                              pos_tol, rot_tol)
            spent += s
            cost_b = _weighted_cost(pe_b, re_b).reshape(RESTART_SEEDS, -1)
            best = cost_b.argmin(0) * bad.numel() + torch.arange(bad.numel(), device=q.device)
            improved = cost_b.min(0).values < _weighted_cost(pe[bad], re[bad])
            pick, into = best[improved], bad[improved]
            q[into], pe[into], re[into] = q_b[pick], pe_b[pick], re_b[pick]
    converged = (pe <= pos_tol) & (re <= rot_tol) & panda.within_limits(q)
    if torch.is_grad_enabled() and T.requires_grad:
        with torch.no_grad():
            J, pose = panda.jacobian(q)
            free = ((q > panda.lower + 1e-6) & (q < panda.upper - 1e-6)).to(q.dtype)
        q = _ImplicitIK.apply(T, q, J, free, pose)
    return IKResult(q.reshape(*shape, 7), converged.reshape(shape), pe.reshape(shape), re.reshape(shape), spent)


def _weighted_cost(pe: torch.Tensor, re: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(pe ** 2 + (ROTATION_WEIGHT * re) ** 2)


MAX_JOINT_STEP = 0.25  # rad between two recorded steps (5 rad/s at 20 Hz) before a path counts as a jump


@dataclass
class PathResult:
    q: torch.Tensor  # (B, T, 7)
    converged: torch.Tensor  # (B, T) bool
    position_error: torch.Tensor  # (B, T)
    rotation_error: torch.Tensor  # (B, T)
    jump: torch.Tensor  # (B, T) bool: the step from t-1 to t is larger than MAX_JOINT_STEP

    @property
    def ok(self) -> torch.Tensor:
        """(B,) every step converged and no jumps."""
        return (self.converged & ~self.jump).all(-1)


def solve_path(panda: Panda, targets: torch.Tensor, *, seeds: torch.Tensor | None = None,
               q_start: torch.Tensor | None = None, pos_tol: float = 2e-4, rot_tol: float = 2e-3) -> PathResult:
    """Joint paths (B, T, 7) through TCP targets (B, T, 4, 4), smooth and on one IK branch.

    seeds (B, T, 7), e.g. the source demonstration's joints: every step is solved at once from its
    seed, then steps that failed or jumped are solved again from the previous step's solution.
    Without seeds the path is solved step by step from q_start (default: home).
    Differentiable with respect to `targets`.
    """
    B, T = targets.shape[:2]
    kw = dict(restarts=0, pos_tol=pos_tol, rot_tol=rot_tol)
    start = q_start if q_start is not None else (seeds[:, 0] if seeds is not None else panda.home)
    start = start.to(panda.dtype).expand(B, 7)
    if seeds is not None:
        first = solve_ik(panda, targets, q0=seeds, iterations=20, **kw)
        q, pe, re = (list(x.unbind(1)) for x in (first.q, first.position_error, first.rotation_error))
        redo = ~first.converged | _jumps(first.q, start[:, None])
    else:
        q, pe, re = [None] * T, [None] * T, [None] * T
        redo = torch.ones(B, T, dtype=torch.bool, device=panda.device)
    previous = start
    for t in range(T):
        rows = redo[:, t].nonzero()[:, 0]
        if rows.numel():
            step = solve_ik(panda, targets[rows, t], q0=previous[rows], iterations=30, **kw)
            if q[t] is None:
                q[t], pe[t], re[t] = step.q, step.position_error, step.rotation_error
            else:
                q[t] = q[t].index_put((rows,), step.q)
                pe[t] = pe[t].index_put((rows,), step.position_error)
                re[t] = re[t].index_put((rows,), step.rotation_error)
        previous = q[t]
    q, pe, re = torch.stack(q, 1), torch.stack(pe, 1), torch.stack(re, 1)
    converged = (pe <= pos_tol) & (re <= rot_tol) & panda.within_limits(q)
    return PathResult(q, converged, pe, re, _jumps(q, start[:, None]))


def _jumps(q: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    previous = torch.cat([start, q[:, :-1]], 1)
    return (q - previous).abs().amax(-1) > MAX_JOINT_STEP
