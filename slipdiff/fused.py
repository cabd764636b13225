"""The solver's local step as one loop over the vertices (numba), for the forward iteration on a CPU.

`deform._local_step` is a few hundred elementwise torch operations over (vertices x variants) arrays,
each a pass through memory; here each vertex's 3x3 matrix and quaternion stay in registers for the
whole step, about 3 times faster for the mug's 9860 vertices and 12 variants (a scratch
measurement). It is the same arithmetic in the same order, so it agrees with the torch step to
rounding: torch's float64 square root is not always correctly rounded, Python's is (the last digit
of a quaternion, 2e-16, differs in about 1 % of them; `tests/test_deform.py` holds them together).
The solver takes it where no gradient is recorded (its iteration runs without a graph, and the
implicit backward records its own steps in torch), on a CPU, in float64; elsewhere torch's.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch


@numba.njit(cache=True, nogil=True, inline="always")
def _rotation(w, x, y, z, r):
    """The rotation matrix of the unit quaternion (w, x, y, z) into r (3, 3): `deform._quat_entries`."""
    xx, yy, zz, xy, xz, yz, wx, wy, wz = x * x, y * y, z * z, x * y, x * z, y * z, w * x, w * y, w * z
    r[0, 0], r[0, 1], r[0, 2] = 1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)
    r[1, 0], r[1, 1], r[1, 2] = 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)
    r[2, 0], r[2, 1], r[2, 2] = 2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)


@numba.njit(cache=True, nogil=True, inline="always")
def _trace(r, a):
    """tr(R^T A), summed as `deform` sums it (row by row, from 0)."""
    total = 0.0
    for i in range(3):
        for k in range(3):
            total = total + r[i, k] * a[i, k]
    return total


# compiled (or loaded from numba's cache) on import, for these C-ordered float64 arrays: a process
# forked after the import (the local backend's workers) has it ready
_ARRAYS = "float64[:, :, :, ::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1]"
_OUTPUTS = "float64[:, :, ::1], float64[:, :, :, ::1], float64[:, :, ::1]"


@numba.njit(f"void({_ARRAYS}, int64, boolean, {_OUTPUTS})", cache=True, nogil=True)
def _local_step_loop(M, q, spread, spoke, steps, similarity, q_out, columns, b0):
    a, r = np.empty((3, 3)), np.empty((3, 3))
    for n in range(M.shape[2]):
        for b in range(M.shape[3]):
            largest = 0.0
            for i in range(3):
                for j in range(3):
                    a[i, j] = M[i, j, n, b]
                    largest = max(largest, abs(a[i, j]))
            eps = 1e-9 * max(largest, 1e-30)
            w, x, y, z = q[0, n, b], q[1, n, b], q[2, n, b], q[3, n, b]
            for _ in range(steps):  # `deform._rotation_steps`
                _rotation(w, x, y, z, r)
                ox = oy = oz = 0.0
                for k in range(3):
                    ox = ox + (r[1, k] * a[2, k] - r[2, k] * a[1, k])
                    oy = oy + (r[2, k] * a[0, k] - r[0, k] * a[2, k])
                    oz = oz + (r[0, k] * a[1, k] - r[1, k] * a[0, k])
                half = 0.5 / (abs(_trace(r, a)) + eps)
                dx, dy, dz = ox * half, oy * half, oz * half
                w, x, y, z = (w - dx * x - dy * y - dz * z, x + dx * w + dy * z - dz * y,
                              y - dx * z + dy * w + dz * x, z + dx * y - dy * x + dz * w)
                norm = math.sqrt(w * w + x * x + y * y + z * z)
                w, x, y, z = w / norm, x / norm, y / norm, z / norm
            _rotation(w, x, y, z, r)
            if similarity:
                scale = min(max(_trace(r, a) / max(spread[n, 0], 1e-30), 0.2), 5.0)
                for i in range(3):
                    for k in range(3):
                        r[i, k] = scale * r[i, k]
            q_out[0, n, b], q_out[1, n, b], q_out[2, n, b], q_out[3, n, b] = w, x, y, z
            for i in range(3):
                half_spoke = 0.0
                for k in range(3):
                    columns[k, n, b, i] = r[i, k]
                    half_spoke = half_spoke + r[i, k] * spoke[n, k]
                b0[n, b, i] = 0.5 * half_spoke


def applies(M: torch.Tensor, q: torch.Tensor) -> bool:
    """Whether the fused step can stand in for torch's: float64 on a CPU, no gradient recorded."""
    return (M.device.type == "cpu" and M.dtype == q.dtype == torch.float64
            and not (torch.is_grad_enabled() and (M.requires_grad or q.requires_grad)))


def local_step(M: torch.Tensor, q: torch.Tensor, spread: torch.Tensor, spoke: torch.Tensor, steps: int,
               similarity: bool):
    """`deform._local_step` (same arguments and results), fused; see the module notes."""
    n, B = M.shape[2:]
    q_out, columns, b0 = torch.empty(4, n, B, dtype=M.dtype), torch.empty(3, n, B, 3, dtype=M.dtype), torch.empty(n, B, 3, dtype=M.dtype)
    arrays = [t.detach().contiguous().numpy() for t in (M, q, spread, spoke)]
    _local_step_loop(*arrays, int(steps), bool(similarity), q_out.numpy(), columns.numpy(), b0.numpy())
    return q_out, columns, b0
