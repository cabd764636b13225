"""The slippage-preserving deformation as a batched, differentiable torch op.

Energy (minimised by local/global alternation, as ARAP and ShapeUp do):

    sum_ij w_ij |(x_i - x_j) - R_i (p_i - p_j)|^2            as-rigid-as-possible, cotangent weights
  + w   sum_k sum_{i in k} |x_i - pi_k(x)_i|^2               slippable regions stay planes, cylinders,
                                                             spheres; preserved regions stay rigid copies
  with x_h = t_h on the handles.

Local step: per-vertex similarities s_i R_i (rotation extraction of Mueller et al. 2016,
warm-started, vectorised; the scale in closed form, as in as-similar-as-possible deformation, so that
a cap whose rim is shrunk shrinks with it instead of folding) and, per region, the closest primitive of its kind to the current positions: a plane whose
normal turns with the region, a cylinder (axis turned with the region, centre and radius by a circle
fit), a sphere, or the rigidly moved rest shape for preserved features. Global step: one sparse
system whose matrix depends only on the canonical mesh, the handle set and the regions, so it is
factorised once (sparse Cholesky, cholespy) and reused for every iteration and every variant.

Everything between the handle targets and the output is torch. Gradients to the targets (and so to
the edit parameters) are those of the converged shape, by implicit differentiation of the fixed point
(`_FixedPoint`), the linear solves using a custom backward that reuses the factorisation.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch

from . import fused
from .defaults import ITERATIONS
from .errors import SlipdiffError
from .fit import algebraic_sphere, tangent_basis

MAX_RHS = 128  # cholespy solves at most this many right-hand sides at once
ANDERSON_DEPTH = 5  # iterates the acceleration mixes
# the default iteration cap (`defaults.ITERATIONS`, 150) and tolerance: the residual is a move of an
# iteration, and the slow modes contract by about 0.99 an iteration, so a tolerance of 1e-5 ends within
# about 0.1 % of the converged shape (1e-3 ended up to 19 % away on the mug);
# `python benchmarks/deform.py --quick`, docs/benchmarks.md
TOL = 1e-5
DIVERGING = 10.0  # a mixed iterate whose residual grows this many times over restarts the acceleration
ADJOINT_TOL = 1e-6  # the adjoint iteration stops when no entry moves more than this (relative to the largest)
ROTATION_STEPS = 2  # warm-started rotation steps per iteration: the fixed point does not depend on it (see `solve`)
# a preserved feature holds its shape harder than a slippable region holds its kind (weights relative
# to `region_weight`): holes in a stretched bracket plate stay round within 1 %
KIND_WEIGHT = {"rigid": 10.0}
# with Constraints.fit_to_handles, the circle of a cylinder region is fitted with its handle vertices
# weighing this many times its free ones: where handles pin it (a wall's end rings, the boundary of a
# tooth flank), its radius and axis follow from them, and the free inside cannot bulge it (the spur
# gear's tooth flanks at x0.88: 8.8 % slippage without, 0.1 % with). Planes' offsets and spheres
# weighted as well made 9 fewer section variants meet the targets (folds on CAD brackets, the real nut).
HANDLE_FIT_WEIGHT = 100.0


@dataclass
class SlipRegion:
    """A region the local step keeps of its kind: 'plane', 'cylinder', 'sphere', 'rigid', or 'support'
    (a plane that stays where it is, its points free to slide in it: what the object stands on)."""

    kind: str
    vertices: torch.Tensor  # (n,) vertex ids
    direction: torch.Tensor | None = None  # rest plane normal or cylinder axis (3,)


@dataclass
class Constraints:
    """What a deformation holds fixed: handle vertices (targets given per variant) and regions."""

    handles: torch.Tensor  # (H,) vertex ids, sorted, unique
    regions: list[SlipRegion] = field(default_factory=list)
    # the local frames of plane, cylinder and sphere vertices stretch along their surface (a linear
    # map of the tangent plane, the normal kept), as the reference method's do: a radius or a height
    # then changes without straining the surface (`SlippageSolver._stretch`)
    stretch: bool = False
    # each cylinder region's circle is fitted with its handles weighing HANDLE_FIT_WEIGHT times its
    # free vertices, so that its parameters follow from the handles (see HANDLE_FIT_WEIGHT)
    fit_to_handles: bool = False

    def key(self) -> tuple:
        """Variants with equal keys share one factorisation."""
        return (tuple(self.handles.tolist()),
                tuple((r.kind, tuple(r.vertices.tolist())) for r in self.regions), self.stretch, self.fit_to_handles)


@dataclass
class DeformResult:
    vertices: torch.Tensor  # (B, N, 3) deformed, unit frame; vertex i corresponds to rest vertex i
    rotations: torch.Tensor  # (B, N, 3, 3) local frame of the deformation at each vertex
    iterations: torch.Tensor  # (B,) iterations until the step fell below tol
    residual: torch.Tensor  # (B,) largest vertex move in the last iteration (unit frame)
    converged: torch.Tensor  # (B,) bool


class _Factor:
    """Sparse Cholesky factorisation of a symmetric positive definite matrix (cholespy)."""

    def __init__(self, matrix: sp.spmatrix, dtype: torch.dtype, device: torch.device):
        from cholespy import CholeskySolverD, CholeskySolverF, MatrixType

        coo = matrix.tocoo()
        solver = CholeskySolverD if dtype == torch.float64 else CholeskySolverF
        idx = dict(device=device)
        try:
            self._solver = solver(coo.shape[0], torch.as_tensor(coo.row, dtype=torch.int32, **idx),
                                  torch.as_tensor(coo.col, dtype=torch.int32, **idx),
                                  torch.as_tensor(coo.data, dtype=torch.float64 if dtype == torch.float64 else torch.float32, **idx),
                                  MatrixType.COO)
        except (ValueError, RuntimeError) as exc:
            raise SlipdiffError(f"the deformation system is singular ({exc}); every part of the mesh needs a handle or a region") from None

    def solve(self, b: torch.Tensor) -> torch.Tensor:
        out = torch.empty_like(b)
        for k in range(0, b.shape[1], MAX_RHS):
            chunk = b[:, k:k + MAX_RHS].contiguous()
            x = torch.empty_like(chunk)
            self._solver.solve(chunk, x)
            out[:, k:k + MAX_RHS] = x
        return out


class _Solve(torch.autograd.Function):
    """x = A^-1 b with the backward A^-1 g (A symmetric), reusing the factorisation."""

    @staticmethod
    def forward(ctx, b, factor):
        ctx.factor = factor
        return factor.solve(b)

    @staticmethod
    def backward(ctx, grad):
        return ctx.factor.solve(grad), None


def cotangent_weights(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric cotangent edge weights w_ij = (cot a + cot b) / 2, clamped to be positive."""
    n = len(vertices)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        u, v = vertices[i] - vertices[o], vertices[j] - vertices[o]
        cot = (u * v).sum(1) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-30)
        rows += [i, j]
        cols += [j, i]
        vals += [cot / 2, cot / 2]
    w = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    w.data = np.maximum(w.data, 1e-3 * np.abs(w.data).mean())  # obtuse CAD triangles give negative cotangents
    return w


class SlippageSolver:
    """Precomputed solver for one mesh and one constraint structure; `solve` runs B variants at once.

    mode: 'slippage' (local similarities, and the regions of `constraints` kept of their kind) or
    'arap' (plain ARAP with the same handles: local rotations, no region terms; the like-for-like
    baseline). compile: run the local step through torch.compile. region_weight: weight of the region terms relative
    to the mean diagonal of the ARAP matrix.
    """

    def __init__(self, rest: torch.Tensor, faces: torch.Tensor, constraints: Constraints, *, mode: str = "slippage",
                 region_weight: float = 10.0, dtype: torch.dtype = torch.float64, device=None, compile: bool = False):
        if mode not in ("slippage", "arap"):
            raise ValueError(f"mode must be 'slippage' or 'arap', not {mode!r}")
        device = torch.device(device or rest.device)
        self.dtype, self.device, self.mode = dtype, device, mode
        # torch.compile fuses the elementwise local step, the covariance assembly and the convergence
        # check (the solver runs about 2x faster on CPU after a one-off compile of seconds); off so
        # short runs start at once
        self._local = torch.compile(_local_step, dynamic=False) if compile else _local_step_fused_where_it_applies
        self._assemble = torch.compile(_assemble_covariance, dynamic=False) if compile else _assemble_covariance
        self._moves = torch.compile(_moves, dynamic=False) if compile else _moves
        self._compact = not compile
        p = rest.detach().cpu().numpy().astype(np.float64)
        n = len(p)
        w = cotangent_weights(p, faces.cpu().numpy())
        lap = sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w
        self.regions = constraints.regions if mode == "slippage" else []
        self.weight = region_weight * float(lap.diagonal().mean())
        counts = np.zeros(n)
        for r in self.regions:
            np.add.at(counts, r.vertices.numpy(), KIND_WEIGHT.get(r.kind, 1.0))
        system = (lap + sp.diags(self.weight * counts + 1e-9)).tocsr()
        handles = constraints.handles.cpu().numpy()
        if len(handles) == 0:
            raise SlipdiffError("a deformation needs at least one handle vertex")
        free = np.setdiff1d(np.arange(n), handles)
        self.free = torch.as_tensor(free, device=device)
        self.handles = constraints.handles.to(device)
        self.regions = self.regions if len(free) else []
        if len(free) == 0:  # every vertex is a handle: the targets are the answer
            self.factor = None
            self.rest = torch.as_tensor(p, dtype=dtype, device=device)
            return
        self.factor = _Factor(system[free][:, free], dtype, device)
        self.coupling = _sparse(system[free][:, handles], dtype, device)
        if self.regions:  # the same system without region terms, for the predictor step
            plain = (lap + sp.diags(np.full(n, 1e-9))).tocsr()
            self.plain = (_Factor(plain[free][:, free], dtype, device), _sparse(plain[free][:, handles], dtype, device))
        # K_d[i, j] = w_ij (p_i - p_j)_d: covariances and the ARAP right-hand side are sparse products
        wc = w.tocoo()
        edge = p[wc.row] - p[wc.col]
        K = [sp.csr_matrix((wc.data * edge[:, d], (wc.row, wc.col)), shape=(n, n)) for d in range(3)]
        self.K_rows = _sparse(sp.vstack(K), dtype, device)  # (3N, N): all K_d x in one product
        self.K_cols = _sparse(sp.hstack(K), dtype, device)  # (N, 3N): sum_d K_d y_d in one product
        # s_i = sum_j w_ij (p_i - p_j)
        self.spoke = torch.as_tensor(np.asarray(w.sum(axis=1)) * p - np.asarray(w @ p), dtype=dtype, device=device)
        self.rest = torch.as_tensor(p, dtype=dtype, device=device)
        # sum_j w_ij |p_i - p_j|^2, the denominator of the closed-form local scale
        spread = np.bincount(wc.row, wc.data * np.square(edge).sum(axis=1), minlength=n)
        self.spread = torch.as_tensor(spread, dtype=dtype, device=device)
        weight = torch.ones(n, dtype=dtype, device=device)  # of each vertex in its cylinder's circle fit
        if constraints.fit_to_handles:
            weight[constraints.handles.to(device)] = HANDLE_FIT_WEIGHT
        fits = [_rest_frame(self.rest, r, weight[r.vertices.to(device)], dtype, device) for r in self.regions]
        self._rest_fits = [dict(f, offset=self._offset(r, f)) for r, f in zip(self.regions, fits)]
        # all region memberships in one list, so region rotations are found in one batched call
        sizes = [len(r.vertices) for r in self.regions]
        ends = np.cumsum([0] + sizes)
        self._slices = [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]
        self._member_ids = torch.cat([r.vertices for r in self.regions]).to(device) if self.regions else None
        self._member_region = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes, dtype=torch.long)).to(device)
        self._region_size = torch.tensor(sizes, dtype=dtype, device=device)
        self._member_rest = torch.cat([f["centred"] for f in self._rest_fits]) if self.regions else None
        self._tangents = _tangent_frames(self.rest, self.regions, wc, edge) if constraints.stretch and self.regions else None

    def _offset(self, region: SlipRegion, rest: dict) -> torch.Tensor:
        """Rest deviation of each vertex from its region's primitive; carried along so rest is a fixed point."""
        pts = self.rest[region.vertices.to(self.device)][None]
        eye = torch.eye(3, dtype=self.dtype, device=self.device)[None]
        return (pts - _PROJECT[region.kind](pts, eye, rest))[0]

    def solve(self, targets: torch.Tensor, *, iterations: int = ITERATIONS, tol: float = TOL,
              accelerate: bool = True, rotation_steps: int = ROTATION_STEPS) -> DeformResult:
        """Deform to handle targets (B, H, 3) (unit frame); returns positions and local frames.

        The iteration starts from rest: give the targets in the object's own frame (bring a posed
        target back to it first). Accelerated, which of several fixed points it reaches depends on
        that start: the unit nut's handles slid 0.22 along the table end 8.8 mm from the slid answer
        (docs/benchmarks.md; plain iterations reach it).

        A variant has converged when an iteration moves no vertex by more than `tol` times the
        largest displacement of any vertex from rest (or by less than 1e-13). accelerate: Anderson
        acceleration of the local/global iteration (Peng et al. 2018): the next iterate mixes the
        last ANDERSON_DEPTH states (positions and rotations) so that their fixed-point residuals
        cancel, which removes the slow creep of parts held by few handles. Off, every iteration is one plain local/global step (what
        libigl's ARAP does). rotation_steps: warm-started rotation steps per iteration; the
        solution does not depend on it, but residuals below about 1e-9 come sooner with 4 (each
        step costs about a sixth of an iteration on the mug).

        Gradients (when the targets require them) are those of the fixed point, not of the
        iterations: the loop runs without a graph, and the backward solves the adjoint equation
        v = g + J^T v (J the Jacobian of one iteration at the solution), by the same accelerated
        iteration (implicit differentiation, as deep equilibrium models do). They are smooth in the
        targets and do not depend on how many iterations the forward took.
        """
        targets = targets.to(self.device, self.dtype)
        if targets.ndim == 2:
            targets = targets[None]
        B, n = targets.shape[0], len(self.rest)
        # inside, vertex-major (N, B, 3): every sparse product then reads and writes without copies
        t = targets.transpose(0, 1).contiguous()
        if self.factor is None:
            x = self.rest[:, None].expand(n, B, 3).clone()
            x[self.handles] = t
            eye = torch.eye(3, dtype=self.dtype, device=self.device).expand(B, n, 3, 3)
            return DeformResult(x.transpose(0, 1), eye, torch.zeros(B, dtype=torch.long), torch.zeros(B, dtype=self.dtype),
                                torch.ones(B, dtype=torch.bool))
        with torch.no_grad():
            x, state, done_at, residual = self._iterate(t.detach(), iterations, tol, accelerate, rotation_steps)
        if torch.is_grad_enabled() and t.requires_grad:
            x = _FixedPoint.apply(t, x, self, state, iterations, accelerate, rotation_steps)
        # the local frames of the solution, warm-started from the last iteration's
        q, _, _ = self._local(self._covariance(x), state[0], self.spread[:, None], self.spoke, rotation_steps,
                              self.mode == "slippage")
        R = _quat_to_matrix(q.permute(1, 2, 0))
        return DeformResult(x.transpose(0, 1), R.transpose(0, 1), done_at.cpu(), residual.cpu(), (done_at < iterations).cpu())

    def _iterate(self, t: torch.Tensor, iterations: int, tol: float, accelerate: bool, steps: int):
        """The local/global iteration from rest to handle targets t (H, B, 3): each variant's iterate
        when it converged (or at the cap), the rotations it was reached with (warm starts), the
        iteration it converged at and its last move.

        Converged variants leave the batch (eager mode; a compiled step would recompile for each
        batch size), so a batch costs the sum of its variants' iterations, not its slowest one's
        times the batch, and each variant's result is the one it would have alone."""
        n, B = len(self.rest), t.shape[1]
        x = self.rest[:, None].expand(n, B, 3).clone()
        x[self.handles] = t
        # per-vertex rotations as quaternion components first, (4, N, B), like the covariances (3, 3, N, B):
        # each entry contiguous, so the compiled local step runs vectorised (six times faster than (N, B, 4))
        q = torch.zeros(4, n, B, dtype=self.dtype, device=self.device)
        q[0] = 1.0
        state = (q, None)
        # convergence is tracked on the device: one flag per iteration crosses to the host (the early stop)
        done_at = torch.full((B,), iterations, dtype=torch.long, device=self.device)
        residual = torch.zeros(B, dtype=self.dtype, device=self.device)
        mixer = _Anderson(ANDERSON_DEPTH) if accelerate else None
        active = torch.arange(B, device=self.device)  # the variants still iterating, by their place in the batch
        final = [x.clone(), q.clone(), None]  # what each variant ends with
        for it in range(iterations):
            x_new, new_state = self._step(x, t, state, steps)
            step, reach = self._moves(x_new, x, self.rest)
            if mixer is None or it == 0:  # the first step fills in the region turns; mixing starts after it
                x, state = x_new, new_state
            else:
                x, state = _mix(mixer, (x, *state), (x_new, *new_state))
            until = done_at[active]
            until = torch.where((step < tol * reach + 1e-13) & (until == iterations), it + 1, until)
            done_at[active], residual[active] = until, step
            done = until < iterations
            finished = bool(done.all()) or it == iterations - 1
            if finished or (self._compact and bool(done.any())):
                leaving = torch.ones_like(done) if finished else done
                final = _store(final, leaving, active, (x, *state))
                if finished:
                    break
                stay = ~done
                active, x, t = active[stay], x[:, stay], t[:, stay]
                state = (state[0][:, :, stay], None if state[1] is None else state[1][:, stay])
                if mixer is not None:
                    mixer.select(stay)
        return final[0], (final[1], final[2]), done_at, residual

    def _step(self, x: torch.Tensor, t: torch.Tensor, state: tuple, steps: int) -> tuple[torch.Tensor, tuple]:
        """One local/global iteration x -> G(x) for handle targets t; state: the rotations (vertex
        quaternions, region turns) it starts from and returns, warm-started (`steps` each)."""
        q, turns = state
        M = self._covariance(x)
        q, columns, b0 = self._local(M, q, self.spread[:, None], self.spoke, steps, self.mode == "slippage")
        if self._tangents is not None:
            columns, b0 = self._stretch(M, q, columns, b0)
        b = self._arap_rhs(columns, b0)
        if not self.regions:
            return self._global(b, None, t, self.factor, self.coupling), (q, turns)
        # predictor without region terms, then project its positions: projecting the old x would hold
        # every region back from sliding along itself
        pred = self._global(b, None, t, *self.plain)
        proj, turns = self._projections(pred, q, turns, steps)
        return self._global(b, proj, t, self.factor, self.coupling), (q, turns)

    def _stretch(self, M, q, columns, b0):
        """The local transforms of the vertices on planes, cylinders and spheres as T = R (U A U^T + n n^T):
        R the rotation of the local step, U (3, 2) the rest tangent plane, n its normal, and A the 2x2
        linear map of the tangent plane that best carries the rest edges onto the current ones after R
        (A = U^T R^T M U (U^T S U)^-1, S the rest edges' second moment)."""
        ids, U, normal, G_inv = self._tangents
        R = _quat_to_matrix(q[:, ids].permute(1, 2, 0))  # (n, B, 3, 3)
        Mi = M[:, :, ids].permute(2, 3, 0, 1)
        Ub = U[:, None]
        A = Ub.transpose(-1, -2) @ R.transpose(-1, -2) @ Mi @ Ub @ G_inv[:, None]
        T = R @ (Ub @ A @ Ub.transpose(-1, -2) + (normal[:, :, None] * normal[:, None, :])[:, None])
        columns = columns.clone()
        columns[:, ids] = T.permute(3, 0, 1, 2)
        b0 = b0.clone()
        b0[ids] = 0.5 * (T @ self.spoke[ids][:, None, :, None])[..., 0]
        return columns, b0

    def _covariance(self, x: torch.Tensor) -> torch.Tensor:
        """M_i = sum_j w_ij (x_i - x_j)(p_i - p_j)^T for x (N, B, 3); entries first: shape (3, 3, N, B)."""
        n, B, _ = x.shape
        kx = torch.sparse.mm(self.K_rows, x.reshape(n, 3 * B)).reshape(3, n, B, 3)
        return self._assemble(x, self.spoke, kx[0], kx[1], kx[2])

    def _arap_rhs(self, columns: torch.Tensor, b0: torch.Tensor) -> torch.Tensor:
        """b_i = 1/2 sum_j w_ij (T_i + T_j)(p_i - p_j), from the local transforms' columns (3, N, B, 3)."""
        n, B = b0.shape[:2]
        base = (b0 + 1e-9 * self.rest[:, None]).reshape(n, 3 * B)
        return torch.addmm(base, self.K_cols, columns.reshape(3 * n, 3 * B), alpha=0.5).reshape(n, B, 3)

    def _global(self, b, proj, t, factor, coupling) -> torch.Tensor:
        """Solve for the free vertices given the ARAP right-hand side b (N, B, 3), region targets
        (N, B, 3) and handle targets t (H, B, 3)."""
        n, B = b.shape[:2]
        if proj is not None:
            b = b + self.weight * proj
        rhs = torch.addmm(b[self.free].reshape(len(self.free), 3 * B), coupling, t.reshape(len(self.handles), 3 * B), alpha=-1)
        sol = _Solve.apply(rhs, factor).reshape(len(self.free), B, 3)
        x = torch.empty(n, B, 3, dtype=self.dtype, device=self.device)
        x.index_copy_(0, self.free, sol)  # in place into a fresh tensor: autograd records both
        return x.index_copy_(0, self.handles, t)

    def _projections(self, x: torch.Tensor, q: torch.Tensor, turns: torch.Tensor | None, steps: int):
        """Per-vertex sum over regions of closest-primitive positions (N, B, 3), and the region rotations
        (started, on the first call, from the mean of the vertex rotations q (4, N, B))."""
        B = x.shape[1]
        k, ids = self._member_region, self._member_ids
        pts = x[ids]
        size = self._region_size[:, None, None]
        mean = torch.zeros(len(self.regions), B, 3, dtype=self.dtype, device=self.device).index_add(0, k, pts)
        cur = pts - (mean / size)[k]
        cov = torch.zeros(len(self.regions), B, 3, 3, dtype=self.dtype, device=self.device)
        cov = cov.index_add(0, k, cur[..., :, None] * self._member_rest[:, None, None, :])
        if turns is None:
            guess = torch.zeros_like(cov).index_add(0, k, _quat_to_matrix(q.permute(1, 2, 0)[ids]))
            turns = _matrix_to_quat_guess(guess / size[..., None])
        turns = _rotation_part(cov, turns, steps=steps + 2)
        turn_m = _quat_to_matrix(turns)  # (K, B, 3, 3)
        total = torch.zeros_like(x)
        for j, (region, rest) in enumerate(zip(self.regions, self._rest_fits)):
            sl = self._slices[j]
            near = pts[sl].transpose(0, 1)  # (B, n, 3), the layout the projections use
            target = _PROJECT[region.kind](near, turn_m[j], rest) + torch.einsum("bij,nj->bni", turn_m[j], rest["offset"])
            target = target * KIND_WEIGHT.get(region.kind, 1.0)
            total = total.index_add(0, ids[sl], target.transpose(0, 1))
        return total, turns


class _FixedPoint(torch.autograd.Function):
    """The solution x* = G(x*, t) of the local/global iteration, differentiated implicitly.

    The iteration's state z = (positions, vertex rotations, region turns) is a fixed point of one
    iteration z = G(z, t); so dL/dt = (dG/dt)^T v with v = g + (dG/dz)^T v (g = dL/dx*, zero for the
    rotations). v is found by the same Anderson-accelerated iteration as the forward, one
    vector-Jacobian product of G per step; the rotations are part of z, so the result is exact however
    few rotation steps an iteration takes.
    """

    @staticmethod
    def forward(ctx, t, x, solver, state, iterations, accelerate, steps):
        ctx.solver, ctx.iterations, ctx.accelerate, ctx.steps = solver, iterations, accelerate, steps
        ctx.z = (x.detach(), *(s.detach() for s in state if s is not None))
        ctx.save_for_backward(t)
        return x.clone()

    @staticmethod
    def backward(ctx, g):
        (t,) = ctx.saved_tensors
        solver = ctx.solver
        with torch.enable_grad():
            z = [part.clone().requires_grad_() for part in ctx.z]
            t = t.detach().requires_grad_()
            x1, state = solver._step(z[0], t, (z[1], z[2] if len(z) > 2 else None), ctx.steps)
            out = [x1, *(s for s in state if s is not None)]
            v = [g, *(torch.zeros_like(part) for part in z[1:])]
            mixer = _Anderson(ANDERSON_DEPTH) if ctx.accelerate else None
            for _ in range(ctx.iterations):
                jv = torch.autograd.grad(out, z, v, retain_graph=True)
                new = [jv[0] + g, *jv[1:]]
                flat, flat_new = _flatten(v), _flatten(new)
                moved = (flat_new - flat).abs().amax(dim=1)
                flat = mixer.next(flat, flat_new) if mixer is not None else flat_new
                v = _unflatten(flat, v)
                if bool((moved <= ADJOINT_TOL * flat.abs().amax(dim=1)).all()):
                    break
            (gt,) = torch.autograd.grad(out, t, v)
        return gt, None, None, None, None, None, None


def _mix(mixer: _Anderson, z: tuple, z_new: tuple) -> tuple[torch.Tensor, tuple]:
    """One Anderson step on the whole state (positions, vertex rotations, region turns): the rotations
    are mixed with the positions they belong to (mixing positions alone leaves the rotations a hidden
    state that stalls the acceleration), then put back on the unit sphere."""
    parts = [p for p in z if p is not None]
    mixed = _unflatten(mixer.next(_flatten(parts), _flatten([p for p in z_new if p is not None])), parts)
    x, q = mixed[0], mixed[1] / mixed[1].pow(2).sum(dim=0, keepdim=True).sqrt()  # (a norm over dim 0 is 30x slower)
    turns = mixed[2] / mixed[2].norm(dim=-1, keepdim=True) if len(mixed) > 2 else None
    return x, (q, turns)


def _store(final: list, leaving: torch.Tensor, active: torch.Tensor, state: tuple) -> list:
    """Write the leaving variants' positions (N, b, 3), rotations (4, N, b) and region turns (K, b, 4)
    into the batch's results at their places `active[leaving]`."""
    at = active[leaving]
    x, q, turns = state
    final[0][:, at], final[1][:, :, at] = x[:, leaving], q[:, :, leaving]
    if turns is not None:
        if final[2] is None:
            final[2] = turns.new_zeros(turns.shape[0], final[0].shape[1], 4)
        final[2][:, at] = turns[:, leaving]
    return final


def _flatten(parts: list[torch.Tensor]) -> torch.Tensor:
    """State tensors (x (N, B, 3), rotations (4, N, B), turns (K, B, 4)) as one (B, M), for `_Anderson`."""
    B = parts[0].shape[1]
    return torch.cat([_variant_major(k, p).reshape(B, -1) for k, p in enumerate(parts)], dim=1)


def _variant_major(k: int, part: torch.Tensor) -> torch.Tensor:
    """The k-th state tensor with its variant dimension first."""
    return part.permute(2, 0, 1) if k == 1 else part.transpose(0, 1)


def _unflatten(flat: torch.Tensor, like: list[torch.Tensor]) -> list[torch.Tensor]:
    """The inverse of `_flatten`, shapes taken from `like`; each part contiguous."""
    out, at = [], 0
    for k, part in enumerate(like):
        shape = _variant_major(k, part).shape
        piece = flat[:, at:at + part.numel() // flat.shape[0]].reshape(shape)
        at += piece.shape[1] * piece.shape[2]
        out.append((piece.permute(1, 2, 0) if k == 1 else piece.transpose(0, 1)).contiguous())
    return out


class _Anderson:
    """Anderson acceleration (type II) of a fixed-point iteration x <- G(x), per variant.

    With the residuals f = G(x) - x of the last `depth` iterates, the next iterate is G(x_k) - dG gamma,
    gamma minimising |f_k - dF gamma| (dF, dG: differences of successive f and G). Safeguarded: where a
    mixed iterate's residual is DIVERGING times the last one's, that variant drops its history and goes
    back to the plain step from the last iterate, which is taken without a check (a tighter guard, a
    restart whenever the residual grows, restarts so often that the acceleration stalls). The
    differences live in ring buffers (B, depth, M) and dF^T dF is updated by one row and column an
    iteration, so each iteration is two batched matrix products. Tensors (B, M): B variants, M state
    entries each.
    """

    def __init__(self, depth: int):
        self.depth, self.count = depth, 0
        self.dF = self.dG = self.gram = self.live = None  # (B, depth, M); (B, depth, depth); (B, depth)
        self.f = self.g = self.norm = self.plain = None

    def select(self, keep: torch.Tensor):
        """Keep the history of the variants `keep` (B,) only: the others have left the batch."""
        for name in ("dF", "dG", "gram", "live", "f", "g", "norm", "plain"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[keep])

    def next(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        f = g - x
        norm = torch.linalg.vecdot(f, f)
        if self.f is None:
            (B, M), m = f.shape, self.depth
            self.dF, self.dG, self.gram = f.new_zeros(B, m, M), f.new_zeros(B, m, M), f.new_zeros(B, m, m)
            self.live = torch.zeros(B, m, dtype=torch.bool, device=f.device)
            self.f, self.g, self.norm, self.plain = f, g, norm, torch.zeros_like(norm, dtype=torch.bool)
            return g
        worse = (norm > DIVERGING * self.norm) & ~self.plain
        slot = self.count % self.depth
        self.count += 1
        df = torch.sub(f, self.f, out=self.dF[:, slot])
        torch.sub(g, self.g, out=self.dG[:, slot])
        # dF_i . df, the new row and column of dF^T dF (as row vector times matrix: BLAS's fast layout)
        row = torch.bmm(df[:, None], self.dF.transpose(1, 2))[:, 0]  # (B, depth)
        self.gram[:, slot], self.gram[:, :, slot] = row, row
        self.live[:, slot] = True
        self.live &= ~worse[:, None]
        live = self.live.to(f.dtype)
        scale = self.gram.diagonal(dim1=1, dim2=2).amax(dim=-1).clamp_min(1e-300)[:, None]
        system = self.gram * (live[:, :, None] * live[:, None, :]) + torch.diag_embed(1e-8 * scale + (1 - live) * scale)
        rhs = torch.bmm(f[:, None], self.dF.transpose(1, 2))[:, 0] * live  # dF_i . f
        gamma = torch.linalg.solve(system, rhs)  # (B, depth); 0 for pairs out of use
        mixed = torch.baddbmm(g[:, None], gamma[:, None], self.dG, alpha=-1)[:, 0]
        self.plain = worse
        if bool(worse.any()):  # rare: those variants take the plain step from their last accepted iterate
            f, g, norm = f.clone(), g.clone(), norm.clone()
            mixed[worse], f[worse], g[worse], norm[worse] = self.g[worse], self.f[worse], self.g[worse], self.norm[worse]
        self.f, self.g, self.norm = f, g, norm
        return mixed


def _sparse(m: sp.spmatrix, dtype, device) -> torch.Tensor:
    m = m.tocsr()
    with warnings.catch_warnings():  # torch flags CSR tensors as beta on every construction
        warnings.simplefilter("ignore", UserWarning)
        return _csr(m, dtype, device)


def _csr(m, dtype, device) -> torch.Tensor:
    return torch.sparse_csr_tensor(torch.as_tensor(m.indptr, dtype=torch.int64), torch.as_tensor(m.indices, dtype=torch.int64),
                                   torch.as_tensor(m.data, dtype=dtype), size=m.shape, device=device)


def _tangent_frames(rest: torch.Tensor, regions: list[SlipRegion], wc, edge: np.ndarray):
    """For the vertices of plane, cylinder and sphere regions (the first region a vertex is in): their
    ids, rest tangent bases U (n, 3, 2), normals (n, 3), and (U^T S U)^-1 (n, 2, 2), S_i = sum_j w_ij
    e_ij e_ij^T the second moment of the rest edges (wc the edge weights, edge their vectors)."""
    dtype, device = rest.dtype, rest.device
    owner: dict[int, torch.Tensor] = {}
    for r in regions:
        if r.kind not in ("plane", "support", "cylinder", "sphere"):
            continue
        ids = r.vertices.to(device)
        pts = rest[ids]
        if r.kind == "sphere":
            c, _ = algebraic_sphere(pts, robust=True)
            normal = pts - c
        elif r.kind == "cylinder":
            a = r.direction.to(device, dtype)
            basis = tangent_basis(a)
            c, _ = algebraic_sphere((pts - pts.mean(0)) @ basis, robust=True)
            normal = (pts - pts.mean(0)) @ basis - c
            normal = normal @ basis.T
        else:
            normal = r.direction.to(device, dtype).expand_as(pts)
        normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-30)
        for i, n in zip(ids.tolist(), normal):
            owner.setdefault(i, n)
    if not owner:
        return None
    ids = torch.tensor(sorted(owner), device=device)
    normal = torch.stack([owner[i] for i in ids.tolist()])
    U = torch.stack([tangent_basis(n) for n in normal])
    second = np.zeros((len(rest), 3, 3))
    np.add.at(second, wc.row, wc.data[:, None, None] * edge[:, :, None] * edge[:, None, :])
    S = torch.as_tensor(second, dtype=dtype, device=device)[ids]
    G = U.transpose(1, 2) @ S @ U
    return ids, U, normal, torch.linalg.inv(G + 1e-12 * torch.eye(2, dtype=dtype, device=device))


def _rest_frame(rest, region: SlipRegion, weights: torch.Tensor, dtype, device) -> dict:
    """What the projection onto `region` needs: rest positions, direction and its basis, and the
    weights (n,) of the region's vertices in a cylinder's circle fit (see HANDLE_FIT_WEIGHT)."""
    pts = rest[region.vertices.to(device)]
    out = {"centred": pts - pts.mean(dim=0), "mean": pts.mean(dim=0), "weights": weights}
    if region.direction is not None:
        a = region.direction.to(device, dtype)
        out["direction"] = a
        out["basis"] = tangent_basis(a)
    return out


def _project_plane(pts, turn, rest):
    n = turn @ rest["direction"]
    n = n / n.norm(dim=-1, keepdim=True)
    h = (pts * n[:, None]).sum(-1)
    return pts - (h - h.mean(dim=1, keepdim=True))[..., None] * n[:, None]


def _project_support(pts, turn, rest):
    n = rest["direction"]
    return pts - ((pts - rest["mean"]) @ n)[..., None] * n


def _project_cylinder(pts, turn, rest):
    a = turn @ rest["direction"]
    a = a / a.norm(dim=-1, keepdim=True)
    basis = turn @ rest["basis"]  # (B, 3, 2), perpendicular to a
    origin = pts.mean(dim=1, keepdim=True)
    d = pts - origin
    along = (d * a[:, None]).sum(-1, keepdim=True)
    xy = d @ basis
    c, r = algebraic_sphere(xy, weights=rest["weights"])  # the circle in the plane perpendicular to a
    radial = xy - c[:, None]
    radial = radial / radial.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return origin + ((c[:, None] + r[:, None, None] * radial) @ basis.transpose(1, 2)) + along * a[:, None]


def _project_sphere(pts, turn, rest):
    c, r = algebraic_sphere(pts)
    d = pts - c[:, None]
    return c[:, None] + r[:, None, None] * d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _project_rigid(pts, turn, rest):
    return pts.mean(dim=1, keepdim=True) + torch.einsum("bij,nj->bni", turn, rest["centred"])


_PROJECT = {"plane": _project_plane, "cylinder": _project_cylinder, "sphere": _project_sphere, "rigid": _project_rigid,
            "support": _project_support}


def _quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    r = _quat_entries(*q.unbind(-1))
    return torch.stack([torch.stack(row, dim=-1) for row in r], dim=-2)


def _matrix_to_quat_guess(m: torch.Tensor) -> torch.Tensor:
    """A unit quaternion near the rotation part of m (B, 3, 3); a start for `_rotation_part`."""
    w = torch.sqrt(torch.clamp(1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2], min=1e-6)) / 2
    q = torch.stack([w, (m[..., 2, 1] - m[..., 1, 2]) / (4 * w), (m[..., 0, 2] - m[..., 2, 0]) / (4 * w),
                     (m[..., 1, 0] - m[..., 0, 1]) / (4 * w)], dim=-1)
    return q / q.norm(dim=-1, keepdim=True)


def _local_step(M: torch.Tensor, q: torch.Tensor, spread: torch.Tensor, spoke: torch.Tensor, steps: int,
                similarity: bool):
    """Per-vertex rotations (warm-started quaternions q (4, N, B)) from covariances M (3, 3, N, B), and
    what the global step needs of the local transforms T_i (the rotation, or for similarity the
    rotation scaled by s_i = tr(R_i^T M_i) / sum_j w_ij |e_ij|^2): their columns (3, N, B, 3) and
    1/2 T_i s_i (N, B, 3)."""
    a = [[M[i, j] for j in range(3)] for i in range(3)]
    w, x, y, z = _rotation_steps(a, q.unbind(0), steps)
    r = _quat_entries(w, x, y, z)
    if similarity:
        scale = (sum(r[i][k] * a[i][k] for i in range(3) for k in range(3)) / spread.clamp_min(1e-30)).clamp(0.2, 5.0)
        r = [[scale * e for e in row] for row in r]
    columns = torch.stack([torch.stack([r[i][d] for i in range(3)], dim=-1) for d in range(3)])
    b0 = 0.5 * torch.stack([sum(r[i][k] * spoke[:, k, None] for k in range(3)) for i in range(3)], dim=-1)
    return torch.stack([w, x, y, z]), columns, b0


def _local_step_fused_where_it_applies(M, q, spread, spoke, steps: int, similarity: bool):
    """`_local_step`, through `fused` where it applies (a CPU, float64, no gradient recorded)."""
    return (fused.local_step if fused.applies(M, q) else _local_step)(M, q, spread, spoke, steps, similarity)


def _moves(x_new: torch.Tensor, x: torch.Tensor, rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per variant, the largest coordinate move of an iteration and the largest from rest."""
    n, B, _ = x.shape
    return tuple((a - b).abs().reshape(n, 3 * B).amax(dim=0).reshape(B, 3).amax(dim=1) for a, b in ((x_new, x), (x_new, rest[:, None])))


def _assemble_covariance(x: torch.Tensor, spoke: torch.Tensor, k0, k1, k2) -> torch.Tensor:
    """M[i, d] = x_i s_i[d] - (K_d x)_i, entries first: shape (3, 3, N, B)."""
    return torch.stack([torch.stack([x[..., i] * spoke[:, d, None] - k[..., i] for d, k in enumerate((k0, k1, k2))])
                        for i in range(3)])


def _rotation_part(A: torch.Tensor, q: torch.Tensor, steps: int) -> torch.Tensor:
    """Rotation maximising tr(R^T A) for each 3x3 A (..., 3, 3), as unit quaternions (..., 4) warm-started from q."""
    return torch.stack(_rotation_steps([[A[..., i, j] for j in range(3)] for i in range(3)], q.unbind(-1), steps), dim=-1)


def _rotation_steps(a, q, steps: int):
    """The rotation maximising tr(R^T A) (Mueller et al. 2016) for matrices given entry by entry (a[i][j],
    tensors of one shape), warm-started from the quaternion components q = (w, x, y, z); returns its components.

    Each step turns R about omega = sum_k r_k x a_k / (|sum_k r_k . a_k| + eps) (r_k, a_k the columns).
    Always a proper rotation, smooth in A, and a few dozen elementwise operations over all matrices at once.
    """
    eps = 1e-9 * functools.reduce(torch.maximum, [e.abs() for row in a for e in row]).clamp_min(1e-30)
    w, x, y, z = q
    for _ in range(steps):
        r = _quat_entries(w, x, y, z)
        ox = sum(r[1][k] * a[2][k] - r[2][k] * a[1][k] for k in range(3))
        oy = sum(r[2][k] * a[0][k] - r[0][k] * a[2][k] for k in range(3))
        oz = sum(r[0][k] * a[1][k] - r[1][k] * a[0][k] for k in range(3))
        denom = sum(r[i][k] * a[i][k] for i in range(3) for k in range(3)).abs() + eps
        # turn by omega: the quaternion (1, omega / 2), normalised below, is exp(omega) to second
        # order and has the same fixed point (omega = 0), without trigonometry
        half = 0.5 / denom
        dx, dy, dz = ox * half, oy * half, oz * half
        w, x, y, z = (w - dx * x - dy * y - dz * z, x + dx * w + dy * z - dz * y,
                      y - dx * z + dy * w + dz * x, z + dx * y - dy * x + dz * w)
        norm = torch.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return w, x, y, z


def _quat_entries(w, x, y, z):
    """The rotation matrix of unit quaternions, entry by entry ([row][column] lists of tensors)."""
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    return [[1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
            [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
            [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)]]
