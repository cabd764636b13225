"""The slippage-preserving solver: fixed point, batching, differentiability, reporting."""

from dataclasses import replace

import pytest
import torch
import trimesh
from conftest import edit_context

from slipdiff.augment import augment
from slipdiff.deform import Constraints, SlipRegion, SlippageSolver
from slipdiff.edits import Bulge, EditSet, Height, Preserve, Radial, compile_edits
from slipdiff.fit import fit_cylinder
from slipdiff.presets import preset
from slipdiff.quality import quality


@pytest.fixture(scope="module")
def nut():
    return edit_context("hex_nut")


def _compile(nut, *edits, handles="sections"):
    mesh, regions, groups, frame = nut
    return compile_edits(mesh, regions, groups, frame, EditSet("test", tuple(edits)), handles=handles)


def _bore(nut, scale):
    """The nut's bore scaled, its flats kept rigid (free to move), section handles: only the bore's end
    rings are pinned (about 6 % of the vertices), so the solver places everything else, and an
    iteration cap of 0, identity local transforms or no primitive projection each break the result."""
    return _compile(nut, Radial("bore", scale), Preserve("flats", "rigid"))


def _assert_bore_scaled(nut, c, vertices, scale, rel=2e-3):
    """The solved nut has its bore at `scale` times its radius (a cylinder), the flats moved rigidly, no
    face inverted and every edited vertex on the surface the edit asks for."""
    mesh, regions, groups, _ = nut
    bore = groups["bore"][0]
    assert fit_cylinder(vertices[bore.vertices].double()).radius == pytest.approx(scale * bore.fit.radius, rel=rel)
    figures = quality(mesh, regions, groups, c, vertices.double())
    assert figures["preserved_error"] < 1e-3 and figures["slippage_residual"] < 1e-3, figures
    assert figures["edit_error"] < 5e-4 and figures["inverted_faces"] == 0, figures


def test_a_rigid_motion_of_the_handles_moves_the_solution_rigidly(nut):
    """Identity targets leave the nut as it is; the enlarged bore's handles turned 25 degrees about the
    vertical and slid along the table give the enlarged nut turned and slid the same way, its bore still
    a cylinder of the asked radius (the local step must find the turn: identity frames would shear the
    nut; the primitives must follow the handles: without the projection the bore sags between its
    pinned end rings, turned or not). Plain iterations: started from rest, with the handles slid 0.22
    away, the accelerated iteration settles on another fixed point (8.8 mm from this one on the unit
    nut, its slippage residual 3 times larger; turned too, 4 cm: measured 2026-12-18)."""
    mesh = nut[0]
    c = _bore(nut, 1.0)
    solver = SlippageSolver(mesh.vertices, mesh.faces, c.constraints)
    still = solver.solve(c.targets)
    assert bool(still.converged[0]) and torch.allclose(still.vertices[0], mesh.vertices, atol=1e-10)
    c = _bore(nut, 1.15)
    solver = SlippageSolver(mesh.vertices, mesh.faces, c.constraints)
    turn = torch.tensor(trimesh.transformations.rotation_matrix(0.436, [0, 0, 1])[:3, :3])
    shift = torch.tensor([0.1, -0.2, 0.0], dtype=torch.float64)
    solved = solver.solve(torch.stack([c.targets, c.targets @ turn.T + shift]), iterations=2000, tol=1e-8,
                          accelerate=False)
    assert bool(solved.converged.all())
    edited, moved = solved.vertices
    assert float((moved - (edited @ turn.T + shift)).norm(dim=1).max()) < 1e-5
    _assert_bore_scaled(nut, c, (moved - shift) @ turn, 1.15)


def test_bore_enlarged_flats_kept(nut):
    mesh = nut[0]
    c = _bore(nut, 1.15)
    assert len(c.constraints.handles) < 0.1 * mesh.num_vertices
    result = SlippageSolver(mesh.vertices, mesh.faces, c.constraints).solve(c.targets)
    assert bool(result.converged[0])
    _assert_bore_scaled(nut, c, result.vertices[0], 1.15)


def test_batch_equals_one_by_one(nut):
    mesh = nut[0]
    a, b = _bore(nut, 0.9), _bore(nut, 1.2)
    assert a.constraints.key() == b.constraints.key()
    solver = SlippageSolver(mesh.vertices, mesh.faces, a.constraints)
    both = solver.solve(torch.stack([a.targets, b.targets]), iterations=10, tol=0)
    one = solver.solve(b.targets, iterations=10, tol=0)
    assert torch.allclose(both.vertices[1], one.vertices[0], atol=1e-12)
    # at the default tolerance a variant leaves the batch when it converges: still its own result
    still = _bore(nut, 1.0)  # at rest: done at once
    assert still.constraints.key() == b.constraints.key()
    both = solver.solve(torch.stack([still.targets, b.targets]))
    assert int(both.iterations[0]) < int(both.iterations[1])  # so one left before the other
    for k, c in enumerate((still, b)):
        alone = solver.solve(c.targets)
        assert bool(alone.converged.all()) and int(alone.iterations[0]) == int(both.iterations[k])
        assert torch.allclose(both.vertices[k], alone.vertices[0], atol=1e-12)
    _assert_bore_scaled(nut, b, both.vertices[1], 1.2)


def test_too_few_iterations_are_reported_not_converged(nut):
    mesh = nut[0]
    c = _bore(nut, 1.15)
    solver = SlippageSolver(mesh.vertices, mesh.faces, c.constraints)
    short = solver.solve(c.targets, iterations=2)
    assert not bool(short.converged[0]) and int(short.iterations[0]) == 2 and float(short.residual[0]) > 0
    full = solver.solve(c.targets)
    assert bool(full.converged[0]) and 2 < int(full.iterations[0]) < 150
    # two iterations are far from the converged shape, which has the bore where the edit puts it
    assert float((short.vertices[0] - full.vertices[0]).norm(dim=1).max()) > 1e-3
    _assert_bore_scaled(nut, c, full.vertices[0], 1.15)


def test_float32_matches_float64(nut):
    mesh = nut[0]
    c = _bore(nut, 1.1)
    r64 = SlippageSolver(mesh.vertices, mesh.faces, c.constraints).solve(c.targets, iterations=60, tol=0)
    r32 = SlippageSolver(mesh.vertices, mesh.faces, c.constraints, dtype=torch.float32).solve(c.targets, iterations=60, tol=0)
    assert r32.vertices.dtype == torch.float32
    assert torch.allclose(r32.vertices.double(), r64.vertices, atol=1e-4)
    _assert_bore_scaled(nut, c, r32.vertices[0], 1.1)


@pytest.mark.parametrize("accelerate", [True, False])
def test_gradcheck_of_the_converged_solution_on_a_small_mesh(accelerate):
    """The implicit gradient against finite differences of the solution, with plain and accelerated
    iterations (both run to convergence), for handles turned 29 degrees and moved off the ball: the
    solution turns with them and keeps its rigid cap (within the soft projection's give)."""
    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    rest = torch.tensor(ball.vertices, dtype=torch.float64)
    faces = torch.tensor(ball.faces, dtype=torch.int64)
    handles = torch.tensor([0, 3, 7, 11, 20])
    top = torch.nonzero(rest[:, 2] > 0.2).squeeze(1)
    constraints = Constraints(handles, [SlipRegion("sphere", torch.arange(len(rest))), SlipRegion("rigid", top)])
    solver = SlippageSolver(rest, faces, constraints)
    gen = torch.Generator().manual_seed(0)
    turn = torch.tensor(trimesh.transformations.rotation_matrix(0.5, [0, 0, 1])[:3, :3])
    base = (rest[handles] + 0.05 * torch.randn(len(handles), 3, dtype=torch.float64, generator=gen)) @ turn.T
    weights = torch.randn(len(rest), 3, dtype=torch.float64, generator=gen)
    x = solver.solve(base, iterations=1000, tol=0, accelerate=accelerate).vertices[0]
    # measured 0.044 and 0.134; without iterations, local transforms or the projection: 0.087 to 0.27
    assert float((torch.cdist(x[top], x[top]) - torch.cdist(rest[top], rest[top])).abs().max()) < 0.06
    assert float((x - rest @ turn.T).norm(dim=1).max()) < 0.2

    def f(t):
        return (solver.solve(t, iterations=1000, tol=0, accelerate=accelerate).vertices[0] * weights).sum()

    assert torch.autograd.gradcheck(f, (base.clone().requires_grad_(),), eps=1e-6, atol=1e-5, fast_mode=True)


def test_gradient_of_an_edit_parameter_matches_finite_differences(nut):
    mesh = nut[0]
    probe = torch.arange(0, mesh.num_vertices, 7)

    def solve(scale):
        c = _bore(nut, scale)
        return c, SlippageSolver(mesh.vertices, mesh.faces, c.constraints).solve(c.targets, iterations=300, tol=0).vertices[0]

    def loss(scale):
        return solve(scale)[1][probe].norm(dim=1).sum()

    s = torch.tensor(1.1, dtype=torch.float64, requires_grad=True)
    c, solved = solve(s)
    _assert_bore_scaled(nut, c, solved.detach(), 1.1)
    (grad,) = torch.autograd.grad(solved[probe].norm(dim=1).sum(), s)
    h = 1e-5
    fd = (loss(torch.tensor(1.1 + h, dtype=torch.float64)) - loss(torch.tensor(1.1 - h, dtype=torch.float64))) / (2 * h)
    assert float(grad) == pytest.approx(float(fd), rel=1e-4)
    assert abs(float(grad)) > 1e-3


def test_an_edit_parameter_is_recovered_from_the_shape_it_makes(nut):
    """Shape search through the solver: from the nut's shape with its bore at x1.12, L-BFGS on the
    bore scale (starting at 1), matching only the vertices the solver places (not the handles),
    finds 1.12 within 1e-6 in a few solves (measured: 5 solves, 1.12 - 4e-10), and the shape it
    finds is the enlarged nut."""
    mesh = nut[0]
    solver = SlippageSolver(mesh.vertices, mesh.faces, _bore(nut, 1.0).constraints)

    def placed(scale):
        return solver.solve(_bore(nut, scale).targets, iterations=600, tol=1e-8).vertices[0, solver.free]

    target = placed(1.12)
    scale = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    search = torch.optim.LBFGS([scale], max_iter=12, line_search_fn="strong_wolfe", tolerance_grad=1e-14,
                               tolerance_change=1e-14)

    def closure():
        search.zero_grad()
        loss = (placed(scale) - target).pow(2).sum(dim=1).mean()
        loss.backward()
        return loss

    search.step(closure)
    assert float(scale.detach()) == pytest.approx(1.12, abs=1e-6)
    found = _bore(nut, float(scale.detach()))
    _assert_bore_scaled(nut, found, solver.solve(found.targets, iterations=600, tol=1e-8).vertices[0], 1.12)


GRADIENT_TOL = 1e-4  # a tolerance that means converged, for gradients of the converged shape
MUG_EDITS = {"radius": (1.1, lambda s: (Radial("wall", s), Radial("inner_wall", s, shift_of="wall"))),
             "height": (1.15, lambda s: (Height("wall+inner_wall", s),)),
             "bulge": (0.05, lambda s: (Bulge("wall", s), Bulge("inner_wall", s, reference="wall")))}


@pytest.fixture(scope="module")
def mug():
    return edit_context("mug")


@pytest.mark.parametrize(("edit", "handles"), [(e, "dense") for e in sorted(MUG_EDITS)] + [("radius", "sections")])
def test_gradients_of_the_mug_are_those_of_the_converged_shape(mug, edit, handles):
    """d(mean distance of the handle from the axis) / d(edit parameter): the gradient with 50 and with
    300 iterations allowed equals central differences of the converged shape for h = 1e-3 and 1e-5
    within 1 %: the implicit gradient does not depend on how many iterations the forward took, once
    it has converged (the default tolerance, 1e-3, stops the height edit short by 1-2 %). The converged
    shape meets the quality targets. The default dense handles pin the whole wall and the solver only
    carries the handle along; with section handles on the radial edit (348 of 9860 vertices pinned)
    it places the walls too, so identity local frames or no projection fail that case (the wall
    thickens 1.7 %, the slippage residual is 0.11 %)."""
    mesh, regions, groups, frame = mug
    at, make = MUG_EDITS[edit]
    handle = torch.cat([r.vertices for r in groups["handle"]])

    def compiled(s):
        return compile_edits(mesh, regions, groups, frame, EditSet(edit, make(s)), handles=handles)

    solver = SlippageSolver(mesh.vertices, mesh.faces, compiled(at).constraints)

    def reach(vertices):
        return vertices[..., handle, :].norm(dim=-1).mean(dim=-1)

    s = [at + d for d in (-1e-3, -1e-5, 1e-5, 1e-3)]
    converged = solver.solve(torch.stack([compiled(torch.tensor(v, dtype=torch.float64)).targets for v in s]),
                             iterations=600, tol=1e-10, rotation_steps=4)  # 4: the tail below 1e-9 converges faster
    assert bool(converged.converged.all())
    figures = quality(mesh, regions, groups, compiled(s[1]), converged.vertices[1])
    assert figures["slippage_residual"] < 1e-3 and figures["edit_error"] < 5e-4, figures
    assert figures["preserved_error"] < 1e-3 and figures["inverted_faces"] == 0, figures
    r = reach(converged.vertices)
    differences = [float(r[3] - r[0]) / 2e-3, float(r[2] - r[1]) / 2e-5]
    for iterations in (50, 300):
        scale = torch.tensor(at, dtype=torch.float64, requires_grad=True)
        solved = solver.solve(compiled(scale).targets, iterations=iterations, tol=GRADIENT_TOL)
        (grad,) = torch.autograd.grad(reach(solved.vertices[0]), scale)
        for fd in differences:
            assert float(grad) == pytest.approx(fd, rel=0.01), (iterations, differences)
    assert abs(differences[1]) > 0.05


def test_anderson_acceleration_reaches_the_same_fixed_point_sooner(nut):
    mesh = nut[0]
    c = _bore(nut, 1.2)
    solver = SlippageSolver(mesh.vertices, mesh.faces, c.constraints)
    limit = solver.solve(c.targets, iterations=400, tol=0, accelerate=False).vertices[0]
    plain = solver.solve(c.targets, iterations=400, accelerate=False)
    mixed = solver.solve(c.targets, iterations=400)
    assert bool(plain.converged[0]) and bool(mixed.converged[0])
    assert int(mixed.iterations[0]) < 0.5 * int(plain.iterations[0])  # measured: 23 against 91
    accelerated_limit = solver.solve(c.targets, iterations=400, tol=0).vertices[0]
    assert torch.allclose(accelerated_limit, limit, atol=1e-6)



def test_section_handles_leave_the_inside_of_each_surface_to_the_solver(mug):
    """'sections' pins only where the mug's walls end; the solver finds the rest, each wall kept a
    cylinder, and its local frames stretch along the surface: the radius grows 12 % and the wall keeps
    its thickness. With frames that only scale uniformly (stretch off) the wall thickens: measured
    1.2 % against 0.03 % (before the handles weighed in the walls' fits: over 5 %)."""
    mesh, regions, groups, frame = mug
    edits = EditSet("r", (Radial("wall", 1.12), Radial("inner_wall", 1.12, shift_of="wall")))
    dense, sections = (compile_edits(mesh, regions, groups, frame, edits, handles=h) for h in ("dense", "sections"))
    assert len(sections.constraints.handles) < 0.5 * len(dense.constraints.handles)
    wall = groups["wall"][0]
    thickness = {}
    for stretch in (True, False):
        c = replace(sections, constraints=replace(sections.constraints, stretch=stretch))
        result = SlippageSolver(mesh.vertices, mesh.faces, c.constraints).solve(c.targets)
        figures = quality(mesh, regions, groups, c, result.vertices[0])
        thickness[stretch] = figures["preserved_error"]
        if stretch:
            assert bool(result.converged[0])
            assert fit_cylinder(result.vertices[0][wall.vertices]).radius == pytest.approx(1.12 * wall.fit.radius, rel=2e-3)
            assert figures["edit_error"] < 5e-4 and figures["slippage_residual"] < 1e-3
            assert figures["preserved_error"] < 0.01  # the wall's thickness
        else:
            assert thickness[False] > 0.01 and thickness[False] > 10 * thickness[True]


def test_section_handles_decide_the_primitive_so_shrunk_tooth_flanks_do_not_bulge(monkeypatch):
    """The spur gear's tooth flanks are narrow cylinder strips pinned on their boundary: shrinking the
    gear compresses them, and a cylinder refitted to all their vertices followed the bulging inside
    (slippage 8.8 %, edit error 1.1 %). Fitted with the handles weighing in, the flanks stay on the
    cylinder their boundary gives (measured 0.11 % and 0.04 %)."""
    import slipdiff.deform as deform

    mesh, regions, groups, _ = edit_context("spur_gear")
    shrink = [e for e in preset("gear", set(groups)) if e.name == "widen x0.88 teeth scaled"]
    figures = augment(mesh, shrink, category="gear", handles="sections", regions=regions).variants[0].figures
    assert figures["slippage_residual"] < 0.005 and figures["edit_error"] < 0.001
    monkeypatch.setattr(deform, "HANDLE_FIT_WEIGHT", 1.0)
    unweighted = augment(mesh, shrink, category="gear", handles="sections", regions=regions).variants[0].figures
    assert unweighted["slippage_residual"] > 0.05 and unweighted["edit_error"] > 0.005


@pytest.mark.parametrize("similarity", [False, True])
def test_the_fused_local_step_is_torchs_to_rounding(similarity):
    """`fused.local_step` gives what `deform._local_step` gives (rotations, local transforms' columns,
    their spoke terms) to within rounding, zero matrices and reflections among them, and stands in for
    it only on a CPU in float64 with no gradient recorded."""
    from slipdiff import fused
    from slipdiff.deform import _local_step

    g = torch.Generator().manual_seed(3)
    n, B = 400, 3
    M = torch.randn(3, 3, n, B, generator=g, dtype=torch.float64)
    M[:, :, :4] = 0.0
    M[:, 0, 4:8] *= -1  # reflections: the rotation nearest them
    q = torch.randn(4, n, B, generator=g, dtype=torch.float64)
    q /= q.norm(dim=0, keepdim=True)
    spread = 3 * torch.rand(n, 1, generator=g, dtype=torch.float64)
    spoke = torch.randn(n, 3, generator=g, dtype=torch.float64)
    for steps in (0, 1, 3):
        for mine, theirs in zip(fused.local_step(M, q, spread, spoke, steps, similarity),
                                _local_step(M, q, spread, spoke, steps, similarity)):
            assert mine.shape == theirs.shape
            assert torch.allclose(mine, theirs, rtol=0, atol=1e-13), (steps, float((mine - theirs).abs().max()))
        # the steps turn the rotations, so a step too few or too many is far from it
        fewer = _local_step(M, q, spread, spoke, max(steps - 1, 0), similarity)[0]
        assert steps == 0 or float((fused.local_step(M, q, spread, spoke, steps, similarity)[0] - fewer).abs().max()) > 1e-3
    assert fused.applies(M, q) and not fused.applies(M.float(), q.float())
    recorded = M.clone().requires_grad_()
    assert not fused.applies(recorded, q)
    with torch.no_grad():
        assert fused.applies(recorded, q)


def test_the_solver_reaches_the_same_shape_with_the_fused_local_step(nut, monkeypatch):
    """With the fused local step (the default on a CPU) and with torch's, the solver's variants agree to
    well within its tolerance."""
    from slipdiff import fused

    mesh = nut[0]
    c = _bore(nut, 1.15)
    solver = SlippageSolver(mesh.vertices, mesh.faces, c.constraints)
    calls = []
    local_step = fused.local_step
    monkeypatch.setattr(fused, "local_step", lambda *args: calls.append(1) or local_step(*args))
    with_fused = solver.solve(c.targets)
    assert calls  # the fused step ran
    monkeypatch.setattr(fused, "applies", lambda M, q: False)
    count = len(calls)
    with_torch = solver.solve(c.targets)
    assert len(calls) == count
    assert bool(with_fused.converged.all()) and bool(with_torch.converged.all())
    assert float((with_fused.vertices - with_torch.vertices).abs().max()) < 1e-5
