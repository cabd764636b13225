"""Batched IK: reachable targets converge within limits, warm starts are cheap, gradients are right."""

import torch

from slipdiff import se3
from slipdiff.ik import POSITION_TOL, ROTATION_TOL, solve_ik
from slipdiff.robot import load_panda


def test_random_reachable_targets_converge_within_limits():
    panda = load_panda()
    g = torch.Generator().manual_seed(11)
    targets = panda.fk(panda.random_configurations(300, g))
    result = solve_ik(panda, targets, generator=g)
    assert result.converged.float().mean() >= 0.99
    assert panda.within_limits(result.q).all()
    ok = result.converged
    error = se3.pose_error(panda.fk(result.q[ok]), targets[ok])
    assert error[:, :3].norm(dim=-1).max() <= POSITION_TOL
    assert error[:, 3:].norm(dim=-1).max() <= ROTATION_TOL


def test_warm_start_tracks_a_path_in_few_evaluations():
    panda = load_panda()
    q_path = panda.home + torch.linspace(0, 0.3, 40, dtype=torch.float64)[:, None] * torch.tensor(
        [1.0, 0.5, -0.5, 0.5, 1.0, -0.5, 1.0], dtype=torch.float64)
    targets = panda.fk(q_path)
    result = solve_ik(panda, targets, q0=q_path + 0.01)
    assert result.converged.all()
    assert result.evaluations <= 4 * len(targets)
    assert (result.q - q_path).abs().max() < 0.05  # stays on the same branch


def test_unreachable_target_is_reported_not_converged():
    panda = load_panda()
    target = se3.translation(torch.tensor([[2.0, 0.0, 0.5]], dtype=torch.float64))
    result = solve_ik(panda, target, restarts=2, generator=torch.Generator().manual_seed(0))
    assert not result.converged.any()
    assert result.position_error[0] > 0.5


def test_gradient_with_respect_to_the_target_is_implicit_and_exact():
    panda = load_panda()
    q_star = panda.home.clone()[None]
    T0 = panda.fk(q_star)

    def solve(xi):
        return solve_ik(panda, T0 @ se3.exp(xi), q0=q_star, iterations=60, restarts=0,
                        pos_tol=1e-12, rot_tol=1e-12).q

    xi = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solve, (xi,), eps=1e-6, atol=1e-5)
