import math

import pytest
import torch

from slipdiff import FitError, fit_cylinder, fit_plane, fit_sphere


def _random_rotation(gen):
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=gen))
    return q


def _cylinder_points(n, radius=0.3, height=0.8, arc=2 * math.pi, noise=0.01, seed=0):
    gen = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, dtype=torch.float64, generator=gen) * arc
    z = (torch.rand(n, dtype=torch.float64, generator=gen) - 0.5) * height
    points = torch.stack([radius * theta.cos(), radius * theta.sin(), z], dim=1)
    normals = torch.stack([theta.cos(), theta.sin(), torch.zeros_like(z)], dim=1)
    points = points + noise * radius * torch.randn(points.shape, dtype=torch.float64, generator=gen)
    rot = _random_rotation(gen)
    centre = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    return points @ rot.T + centre, normals @ rot.T, rot[:, 2], centre


@pytest.mark.parametrize("arc", [2 * math.pi, math.pi / 2], ids=["full", "quarter-arc"])
@pytest.mark.parametrize("use_normals", [True, False], ids=["normals", "points-only"])
def test_cylinder_radius_within_half_percent_at_one_percent_noise(arc, use_normals):
    points, normals, axis, centre = _cylinder_points(4000, arc=arc, seed=3)
    fit = fit_cylinder(points, normals if use_normals else None)
    assert fit.converged
    assert abs(fit.radius / 0.3 - 1) < 0.005
    assert abs(float(fit.axis @ axis)) > 0.9999
    # the centre lies on the true axis
    off = fit.center - centre
    assert float((off - (off @ axis) * axis).norm()) < 0.01 * 0.3
    assert fit.height == pytest.approx(0.8, rel=0.03)
    assert 1 <= fit.iterations < 100


def test_cylinder_newton_reaches_gradient_tolerance_from_a_poor_start():
    points, normals, axis, _ = _cylinder_points(2000, noise=0.0, seed=5)
    tilted = normals + 0.3 * axis  # corrupt the normals so the axis start is off by ~17 degrees
    fit = fit_cylinder(points, tilted, tol=1e-10)
    assert fit.converged and fit.iterations >= 2
    assert fit.radius == pytest.approx(0.3, rel=1e-6)
    assert fit.rms < 1e-8


def test_sphere_and_plane_fits():
    gen = torch.Generator().manual_seed(1)
    d = torch.randn(2000, 3, dtype=torch.float64, generator=gen)
    centre = torch.tensor([0.2, 0.1, -0.3], dtype=torch.float64)
    points = centre + 0.4 * d / d.norm(dim=1, keepdim=True) * (1 + 0.01 * torch.randn(2000, 1, dtype=torch.float64, generator=gen))
    sphere = fit_sphere(points)
    assert sphere.radius == pytest.approx(0.4, rel=0.005)
    assert float((sphere.center - centre).norm()) < 0.004
    flat = torch.cat([torch.rand(500, 2, dtype=torch.float64, generator=gen), 0.001 * torch.randn(500, 1, dtype=torch.float64, generator=gen)], 1)
    plane = fit_plane(flat)
    assert abs(float(plane.normal[2])) > 0.9999
    assert plane.rms == pytest.approx(0.001, rel=0.15)


def test_fits_refuse_too_few_or_bad_points():
    with pytest.raises(FitError, match="at least 5 points"):
        fit_cylinder(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(FitError, match="NaN"):
        fit_sphere(torch.full((10, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(FitError, match="shape"):
        fit_plane(torch.zeros(10, 2, dtype=torch.float64))


def test_the_closed_form_derivatives_are_autograds():
    """Newton runs on closed-form gradients and Hessians: they must be autograd's (float64), for the
    cylinder with points beyond both caps and an axis off the points' own, and for the sphere."""
    from slipdiff.fit import _cylinder_derivatives, _cylinder_energy, _sphere_derivatives, _sphere_energy, tangent_basis

    points, _, axis, centre = _cylinder_points(300, height=2.0, noise=0.05, seed=5)
    a0 = torch.nn.functional.normalize(axis + torch.tensor([0.05, -0.08, 0.02], dtype=torch.float64), dim=0)
    cylinder = (points, a0, tangent_basis(a0), points.mean(dim=0), 1e-4, 1e-6)
    x = torch.cat([centre + 0.02, torch.zeros(2, dtype=torch.float64), torch.tensor([0.28, 1.6], dtype=torch.float64)])
    assert int(((points - x[:3]) @ a0).abs().gt(0.8).sum()) > 10  # the caps' term is in play
    for energy, closed, at in [(_cylinder_energy(*cylinder), _cylinder_derivatives(*cylinder), x),
                               (_sphere_energy(points), _sphere_derivatives(points),
                                torch.cat([centre, torch.tensor([0.5], dtype=torch.float64)]))]:
        g, H = closed(at)
        torch.testing.assert_close(g, torch.func.grad(energy)(at), rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(H, torch.func.jacrev(torch.func.grad(energy))(at), rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="t = 0"):  # they are the derivatives at the axis a0 itself
        _cylinder_derivatives(*cylinder)(x + torch.tensor([0, 0, 0, 0.1, 0, 0, 0], dtype=torch.float64))
