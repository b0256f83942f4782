"""forward/ordinates.py: quadrature and spherical harmonics, delta-M, the sweep (exact attenuation
of a beam, energy conservation), the adjoint solve, and the orders >= 2 of slabs against DISORT."""

import math

import numpy as np
import pytest
import torch

from forward.krylov import gmres, implicit_linear_solve
from forward.lights import Medium
from forward.ordinates import (
    SweepGeometry,
    delta_m,
    legendre_polynomials,
    phase_moments,
    quadrature,
    real_spherical_harmonics,
    sweep,
    sweep_transpose,
)

D = torch.float64


@pytest.mark.parametrize("n", [2, 4, 7])
def test_quadrature_integrates_harmonics_exactly(n):
    dirs, w = quadrature(n)
    assert dirs.shape == (2 * n * n, 3)
    assert float(w.sum()) == pytest.approx(4 * math.pi, rel=1e-13)
    Y = real_spherical_harmonics(n - 1, dirs)
    gram = (Y * w[:, None]).t() @ Y
    torch.testing.assert_close(gram, torch.eye(Y.shape[1], dtype=D), atol=1e-12, rtol=0)


def test_addition_theorem():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(20, 3, generator=g, dtype=D)
    b = torch.randn(20, 3, generator=g, dtype=D)
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    L = 5
    Ya, Yb = real_spherical_harmonics(L, a), real_spherical_harmonics(L, b)
    P = legendre_polynomials(L, (a * b).sum(-1))
    k = 0
    for l in range(L + 1):
        lhs = (Ya[:, k : k + 2 * l + 1] * Yb[:, k : k + 2 * l + 1]).sum(-1)
        torch.testing.assert_close(lhs, (2 * l + 1) / (4 * math.pi) * P[l], atol=1e-12, rtol=0)
        k += 2 * l + 1


def test_phase_moments_and_delta_m():
    chi = phase_moments(Medium(1.0, 0.9, 0.8, "henyey_greenstein", 0.0), 8)
    torch.testing.assert_close(chi, 0.8 ** torch.arange(9, dtype=D), atol=1e-9, rtol=0)
    f, chi_s = delta_m(chi, 3)
    assert float(f) == pytest.approx(0.8**4, rel=1e-8)
    assert float(chi_s[0]) == pytest.approx(1.0, rel=1e-12)
    # the Cornette-Shanks moment 1 is its mean cosine
    from forward.phase import cornette_shanks_mean_cosine

    chi_cs = phase_moments(Medium(1.0, 0.9, 0.85, "cornette_shanks", 0.0), 2)
    assert float(chi_cs[1]) == pytest.approx(float(cornette_shanks_mean_cosine(0.85)), rel=1e-6)


def test_sweep_attenuates_a_boundary_beam_exactly_along_an_axis():
    """Radiance entering the grid travels along +z through uniform extinction: after the sweep the
    radiance in that direction at a cell centre is exp(-tau) of the path from the face."""
    nz, h, sigma0 = 12, 0.1, 3.0
    sigma = torch.full((4, 4, nz), sigma0, dtype=D)
    dirs = torch.tensor([[0.0, 0.0, 1.0]], dtype=D)
    geo = SweepGeometry(sigma, (h, h, h), dirs)
    Y = torch.ones(1, 1, dtype=D)  # one "harmonic": the radiance itself, weight 1
    w = torch.ones(1, dtype=D)
    phi = sweep(geo, Y, w, None, None, None, torch.ones(1, 1, dtype=D))
    z_path = h * torch.arange(nz, dtype=D)  # the first plane sits on the face: characteristic from the
    expected = torch.exp(-sigma0 * (z_path + 0.5 * h))  # face (half a cell of extinction 0..sigma0)
    torch.testing.assert_close(phi[0, 0, 1, 1], expected, rtol=1e-12, atol=0)


def _swept_profile(interpolation: str, offset: float, planes: int = 24):
    """A Gaussian profile (variance 4 cells^2 across x) emitted in the first z plane of a nearly
    transparent grid, carried by one direction that moves ``offset`` cells in x per z plane: the
    radiance in the last plane as a function of x (the lateral axis is 64 cells, y uniform)."""
    h = 0.1
    d = torch.tensor([offset, 0.0, 1.0], dtype=D)
    dirs = (d / d.norm())[None]
    sigma = torch.full((64, 4, planes), 1e-4, dtype=D)
    geo = SweepGeometry(sigma, (h, h, h), dirs, interpolation)
    x = torch.arange(64, dtype=D)
    beam = torch.zeros((1, 64, 4, planes), dtype=D)
    beam[0, :, :, 0] = torch.exp(-0.5 * (x - 16.0) ** 2 / 4.0)[:, None]
    out = sweep(geo, torch.ones(1, 1, dtype=D), torch.ones(1, dtype=D), None, beam, torch.ones(1, dtype=D), None)
    return out[0, 0, :, 1, -1]


@pytest.mark.parametrize("offset", [0.3, 0.5, 0.8])
def test_quadratic_sweep_carries_a_profile_without_numerical_diffusion(offset):
    """Light crossing planes obliquely: the exact solution is the emitted profile shifted by
    ``offset`` cells per plane, its width unchanged. The quadratic stencil keeps the centre and the
    variance (4 cells^2) to a few percent after 23 planes; the bilinear one keeps the centre but
    widens the profile by 23 offset (1 - offset) cells^2 (its numerical diffusion), which the test
    can tell: more than 50 % wider."""
    x = torch.arange(64, dtype=D)
    for interpolation in ("quadratic", "linear"):
        p = _swept_profile(interpolation, offset)
        mass = p.sum()
        centre = float((x * p).sum() / mass)
        variance = float(((x - centre) ** 2 * p).sum() / mass)
        assert centre == pytest.approx(16.0 + 23 * offset, abs=0.05)
        if interpolation == "quadratic":
            assert variance == pytest.approx(4.0, rel=0.05)
        else:
            assert variance == pytest.approx(4.0 + 23 * offset * (1 - offset), rel=0.05)
            assert variance > 1.5 * 4.0


def test_sweep_returns_the_source_deep_inside_an_absorbing_medium():
    """With a source function uniform in space (any angular shape up to degree n - 1) in a uniform,
    optically thick medium, the radiance far from the faces is the source itself, I(Omega) = J(Omega),
    in every direction: the sweep must return the source's own moments there (exact quadrature,
    exact interpolation of a uniform field, the linear-source factors summing to 1 - e). Oblique
    directions (lateral stencils), both signs of every axis and unequal cell sizes are exercised."""
    g = torch.Generator().manual_seed(3)
    n = 3
    dirs, w = quadrature(n)
    Y = real_spherical_harmonics(n - 1, dirs)
    shape = (30, 28, 32)
    sigma = torch.full(shape, 12.0, dtype=D)  # 1.2-1.4 optical depths per cell edge
    geo = SweepGeometry(sigma, (0.1, 0.11, 0.1), dirs)
    coeff = torch.randn(2, n * n, generator=g, dtype=D)
    coeff[:, 0] += 5.0
    src = coeff[:, :, None, None, None].expand(-1, -1, *shape).contiguous()
    out = sweep(geo, Y, w, src, None, None, None)
    inner = out[:, :, 12:18, 12:16, 12:20]  # >= 12 cells (> 14 optical depths) from every face
    torch.testing.assert_close(inner, coeff[:, :, None, None, None].expand_as(inner), rtol=1e-5, atol=1e-5)
    # near a face the incoming radiance is missing: the same cells' moments differ there
    assert float((out[:, 0, 0] - coeff[:, 0, None, None]).abs().max()) > 0.1


def test_gmres_and_adjoint_solve():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(30, 30, generator=g, dtype=D) * 0.05
    b = torch.randn(30, generator=g, dtype=D)
    x, info = gmres(lambda v: v - A @ v, b, tol=1e-12, restart=10, max_iter=200)
    torch.testing.assert_close(x, torch.linalg.solve(torch.eye(30, dtype=D) - A, b), atol=1e-10, rtol=0)
    assert info["converged"]

    def T(v, M):
        return M @ v

    Ap = A[:8, :8].clone().requires_grad_()
    bp = b[:8].clone().requires_grad_()
    fn = lambda bb, MM: implicit_linear_solve(T, bb, (MM,), tol=1e-13, restart=30, max_iter=300)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (bp, Ap), eps=1e-6, atol=1e-7, rtol=1e-5)
    # second derivatives: the adjoint is solved through the same Function (a differentiable backward)
    assert torch.autograd.gradgradcheck(fn, (bp, Ap), eps=1e-6, atol=1e-6, rtol=1e-4)
    # and they are the true ones: d/dM of grad_b <c, x> = d/dM (I - M^T)^-1 c, against the closed form
    c = torch.randn(8, generator=g, dtype=D)
    (gb,) = torch.autograd.grad((fn(bp, Ap) * c).sum(), bp, create_graph=True)
    (h,) = torch.autograd.grad(gb[0], Ap)
    Minv = torch.linalg.inv(torch.eye(8, dtype=D) - Ap.detach())
    lam = Minv.t() @ c  # grad_b = (I - M)^-T c; d lam_0 / dM_ij = lam_i (I - M)^-1_j0
    torch.testing.assert_close(h, lam[:, None] * Minv[:, 0][None, :], atol=1e-9, rtol=1e-7)


def _two_ball_scene(resolution: int, pixels: int):
    """Two metaballs (centres km, radii km, densities), their grid spec at ``resolution`` voxels
    along the longest axis and a square camera of ``pixels`` px 2 km away: the gradient checks' scene."""
    from forward.camera import PinholeCamera
    from forward.metaballs import grid_spec_for_metaballs

    c = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.1, 0.1]], dtype=D)
    r = torch.tensor([0.35, 0.25], dtype=D)
    d = torch.tensor([1.0, 0.8], dtype=D)
    cam = PinholeCamera(torch.tensor([0.1, -2.0, 0.2], dtype=D), torch.zeros(3, dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, pixels, pixels)
    return c, r, d, grid_spec_for_metaballs(c, r, resolution), cam


def test_render_with_discrete_ordinates_gradcheck():
    """float64 gradcheck of the orders >= 2 through the whole render (voxelise -> sun sweep ->
    delta-M -> ordinates solve with its adjoint -> scaled camera march) in centres, extinction,
    albedo, g and the sun direction (of a weighted sum of the pixels: one adjoint solve per check).
    Second derivatives: ``test_render_with_discrete_ordinates_gradgradcheck``."""
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Sun
    from forward.metaballs import voxelize_metaballs
    from forward.render import RenderSettings, render

    c, r, d, spec, cam = _two_ball_scene(6, 3)
    settings = RenderSettings(step_voxels=0.7, multiple_scattering="discrete_ordinates", ordinates_n=2,
                              ordinates_tol=1e-10, ms_downsample=1)

    def fn(c, ext, albedo, g, sun_dir):
        grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
        med = Medium(ext, albedo, g, "henyey_greenstein", 0.0)
        out = render(grid, med, Sun(sun_dir / sun_dir.norm(), torch.ones(3, dtype=D)), ConstantSky(torch.zeros(3, dtype=D)),
                     cam, settings)
        img = out.components["sun_ordinates"]
        return (img * torch.linspace(0.5, 1.5, img.numel(), dtype=D).reshape(img.shape)).sum()[None]

    inputs = (c.clone().requires_grad_(), torch.tensor(6.0, dtype=D, requires_grad=True),
              torch.tensor(0.95, dtype=D, requires_grad=True), torch.tensor(0.6, dtype=D, requires_grad=True),
              torch.tensor([0.4, -0.5, 0.77], dtype=D, requires_grad=True))
    assert float(fn(*inputs).detach().abs().max()) > 0
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-8, rtol=1e-4)


def test_render_with_discrete_ordinates_gradgradcheck():
    """float64 gradgradcheck through the whole render with the sun's and the sky's orders >= 2 in
    the ordinates solve, in extinction, albedo and g: the adjoint's backward is itself
    differentiable (a JVP by the double-VJP trick, Hessian-vector products)."""
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Sun
    from forward.metaballs import voxelize_metaballs
    from forward.render import RenderSettings, render

    c, r, d, spec, cam = _two_ball_scene(5, 2)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    settings = RenderSettings(step_voxels=0.7, multiple_scattering="discrete_ordinates", ordinates_n=2,
                              ordinates_tol=1e-11, ms_downsample=1, sky_elements=6)
    sun_dir = torch.tensor([0.4, -0.5, 0.77], dtype=D)

    def fn(ext, albedo, g):
        med = Medium(ext, albedo, g, "henyey_greenstein", 0.0)
        out = render(grid, med, Sun(sun_dir / sun_dir.norm(), torch.ones(3, dtype=D)),
                     ConstantSky(torch.full((3,), 0.3, dtype=D)), cam, settings)
        img = out.components["sun_ordinates"] + out.components["sky_ordinates"]
        return (img * torch.linspace(0.5, 1.5, img.numel(), dtype=D).reshape(img.shape)).sum()[None]

    inputs = (torch.tensor(6.0, dtype=D, requires_grad=True), torch.tensor(0.95, dtype=D, requires_grad=True),
              torch.tensor(0.6, dtype=D, requires_grad=True))
    y = fn(*inputs)
    (h,) = torch.autograd.grad(torch.autograd.grad(y, inputs[0], create_graph=True)[0], inputs[0])
    assert float(y.detach()) > 0 and float(h) != 0.0  # a real, non-zero second derivative is checked
    assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-4)


def test_conservative_cloud_vanishes_in_a_uniform_sky():
    """Radiative equilibrium: a non-absorbing cloud (albedo 1) inside a uniform radiance field leaves
    the field unchanged, so under a uniform sky with no sun it must be invisible. With the sky as the
    ordinates solve's boundary source (all orders, the delta-M forward peak in the transmitted
    beam) the image is the sky to 0.05 %; first-order sky light from 26 elements plus the diffusion
    leaves the cloud visible (measured: -41 % in the mean here)."""
    from forward.camera import PinholeCamera
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Sun
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs
    from forward.render import RenderSettings, render

    c = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.1, 0.15], [-0.25, -0.1, 0.2]], dtype=D)
    r = torch.tensor([0.4, 0.3, 0.25], dtype=D)
    d = torch.tensor([1.0, 0.8, 0.6], dtype=D)
    spec = grid_spec_for_metaballs(c, r, 16)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    cam = PinholeCamera(torch.tensor([0.6, -2.5, 0.6], dtype=D), torch.tensor([0.0, 0.0, 0.05], dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, 12, 9)
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=D))
    sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.zeros(3, dtype=D))
    med = Medium(torch.tensor(20.0, dtype=D), 1.0, 0.85, "henyey_greenstein", 0.0)
    res = render(grid, med, sun, sky, cam, RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=4,
                                                          sky_elements=26, ordinates_tol=1e-6))
    cloud = res.alpha > 0.3
    assert bool(cloud.any()) and float(res.alpha.max()) > 0.99
    rel = (res.radiance / sky.radiance - 1)[cloud]
    assert float(rel.abs().max()) < 1e-3
    old = render(grid, med, sun, sky, cam, RenderSettings(multiple_scattering="diffusion", sky_elements=26))
    assert float((old.radiance / sky.radiance - 1)[cloud].mean()) < -0.1  # the check can tell


@pytest.mark.parametrize("interpolation", ["quadratic", "linear"])
@pytest.mark.parametrize("n, shape, spacing", [(2, (5, 4, 6), (0.1, 0.13, 0.07)), (4, (6, 7, 5), (0.2, 0.1, 0.1)),
                                               (5, (4, 5, 6), (0.1, 0.1, 0.3))])
def test_sweep_transpose_is_the_exact_transpose(n, shape, spacing, interpolation):
    """<sweep(s), G> = <s, sweep_transpose(G)> for random sources and adjoints on unequal cells
    (every axis dominant for some directions, both signs): the adjoint solve's operator is the
    transpose of the forward one to rounding, so the gradients it gives are the exact gradients
    of the discrete solve; and a deliberately mirrored stencil fails the identity."""
    torch.manual_seed(n)
    sigma = torch.rand(shape, dtype=D) * 10
    dirs, w = quadrature(n, dtype=D)
    Y = real_spherical_harmonics(n - 1, dirs)
    geo = SweepGeometry(sigma, spacing, dirs, interpolation)
    s = torch.randn((2, n * n) + shape, dtype=D)
    G = torch.randn((2, n * n) + shape, dtype=D)
    lhs = float((sweep(geo, Y, w, s, None, None, None) * G).sum())
    assert abs(lhs - float((s * sweep_transpose(geo, Y, w, G)).sum())) < 1e-12 * max(1.0, abs(lhs))
    for gr in geo.groups:
        gr["W"] = gr["W"].flip(-1, -2)
    assert abs(lhs - float((s * sweep_transpose(geo, Y, w, G)).sum())) > 1e-6 * abs(lhs)


@pytest.mark.parametrize("ground", [False, True])
def test_constant_sky_solved_as_one_shape_equals_the_three_colours(ground):
    """A ConstantSky goes through the ordinates solve as one angular shape (two with a ground
    radiance) times its colours; a callable sky with the same radiance takes the general path (the
    three colours solved together). Same image and same gradients in the sky radiance."""
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Sun
    from forward.metaballs import voxelize_metaballs
    from forward.render import RenderSettings, render

    c, r, d, spec, cam = _two_ball_scene(6, 3)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    settings = RenderSettings(step_voxels=0.7, multiple_scattering="discrete_ordinates", ordinates_n=3,
                              ordinates_tol=1e-10, ms_downsample=1, sky_elements=6)
    med = Medium(torch.tensor(8.0, dtype=D), 0.97, 0.7, "henyey_greenstein", 0.0)
    sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.zeros(3, dtype=D))

    def images(radiance, ground_radiance):
        constant = ConstantSky(radiance, ground_radiance)

        class General:  # any sky with a radiance(directions) method
            @staticmethod
            def radiance(directions):
                up = radiance.expand(*directions.shape[:-1], 3)
                if ground_radiance is None:
                    return up
                return torch.where(directions[..., 2:3] < 0, ground_radiance.expand_as(up), up)

        return [render(grid, med, sun, sky, cam, settings) for sky in (constant, General())]

    rad = torch.tensor([0.2, 0.3, 0.5], dtype=D, requires_grad=True)
    gr = torch.tensor([0.1, 0.08, 0.05], dtype=D, requires_grad=True) if ground else None
    a, b = images(rad, gr)
    assert a.info["sky_ordinates"]["sky_shapes"] == (2 if ground else 1)
    assert b.info["sky_ordinates"]["sky_shapes"] == 3
    ia, ib = a.components["sky_ordinates"], b.components["sky_ordinates"]
    assert float(ia.detach().max()) > 0.01
    assert torch.allclose(ia, ib, rtol=1e-7, atol=1e-12)
    weights = torch.linspace(0.5, 1.5, ia.numel(), dtype=D).reshape(ia.shape)
    wrt = [rad] + ([gr] if gr is not None else [])
    ga = torch.autograd.grad((ia * weights).sum(), wrt)
    gb = torch.autograd.grad((ib * weights).sum(), wrt)
    for x, y in zip(ga, gb, strict=True):
        assert float(x.abs().max()) > 0 and torch.allclose(x, y, rtol=1e-6, atol=1e-12)


def test_summing_towards_the_eye_on_the_grid_equals_the_per_sample_harmonics(monkeypatch):
    """For a pinhole camera the light reaching the eye from x travels along (eye - x) / |eye - x|, so
    the ordinates' harmonics are summed on the grid (forward.ordinates.project_towards_eye) when the
    direction to the eye is smooth across a cell. Against the per-sample evaluation on a camera 10 km
    away (the criterion holds): the same image to 2e-3 (the interpolation of the harmonics across a
    cell; measured 1.1e-3), where summing towards a mirrored eye is off by more than 1e-2; float64
    gradcheck of the grid path in the extinction and g. (Not in the camera position: the render's
    ray sampling is not differentiable there, even for single scattering.)"""
    import forward.ordinates as ordinates
    from forward.camera import PinholeCamera
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Sun
    from forward.metaballs import voxelize_metaballs
    from forward.render import RenderSettings, render

    c, r, d, spec, _ = _two_ball_scene(12, 8)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    settings = RenderSettings(step_voxels=0.7, multiple_scattering="discrete_ordinates", ordinates_n=4,
                              ordinates_tol=1e-9, ms_downsample=1, sky_elements=6)
    sun = Sun(torch.tensor([0.4, -0.5, 0.77], dtype=D) / torch.tensor([0.4, -0.5, 0.77], dtype=D).norm(),
              torch.ones(3, dtype=D))
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=D))

    def image(ext, eye, forced=None, g=0.8):
        if forced is not None:
            monkeypatch.setattr(ordinates, "towards_eye_is_smooth", lambda *a, **k: forced)
        cam = PinholeCamera(eye, torch.zeros(3, dtype=D), torch.tensor([0.0, 0.0, 1.0], dtype=D), 7.0, 8, 8)
        out = render(grid, Medium(ext, 0.97, g, "henyey_greenstein", 0.0), sun, sky, cam, settings)
        monkeypatch.undo()
        return out

    eye = torch.tensor([0.8, -10.0, 1.6], dtype=D)
    ext = torch.tensor(10.0, dtype=D)
    auto = image(ext, eye)
    assert auto.info["ordinates_towards_eye"] is True
    per_sample = image(ext, eye, forced=False)
    assert per_sample.info["ordinates_towards_eye"] is False
    cloud = per_sample.alpha > 0.3
    assert int(cloud.sum()) > 10
    for name in ("sun_ordinates", "sky_ordinates"):
        a, b = auto.components[name][cloud], per_sample.components[name][cloud]
        assert float(b.min()) > 0
        assert float(((a - b).abs() / b).max()) < 2e-3, name
    # the same check can tell a wrong direction: sum the harmonics towards a mirrored eye
    project = ordinates.project_towards_eye
    monkeypatch.setattr(ordinates, "project_towards_eye", lambda coeff, spec, e: project(coeff, spec, -e))
    cam = PinholeCamera(eye, torch.zeros(3, dtype=D), torch.tensor([0.0, 0.0, 1.0], dtype=D), 7.0, 8, 8)
    wrong = render(grid, Medium(ext, 0.97, 0.8, "henyey_greenstein", 0.0), sun, sky, cam, settings)
    monkeypatch.undo()
    a, b = wrong.components["sun_ordinates"][cloud], per_sample.components["sun_ordinates"][cloud]
    assert wrong.info["ordinates_towards_eye"] is True and float(((a - b).abs() / b).max()) > 1e-2

    def fn(ext, g):
        img = image(ext, eye, forced=True, g=g).components["sun_ordinates"]
        return (img * torch.linspace(0.5, 1.5, img.numel(), dtype=D).reshape(img.shape)).sum()[None]

    settings = RenderSettings(step_voxels=0.7, multiple_scattering="discrete_ordinates", ordinates_n=2,
                              ordinates_tol=1e-10, ms_downsample=1)
    c, r, d, spec, _ = _two_ball_scene(6, 3)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    eye = torch.tensor([0.1, -2.0, 0.2], dtype=D)
    inputs = (torch.tensor(6.0, dtype=D, requires_grad=True), torch.tensor(0.6, dtype=D, requires_grad=True))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-8, rtol=1e-4)


@pytest.mark.parametrize("model, g", [("henyey_greenstein", 0.85), ("cornette_shanks", 0.8), ("henyey_greenstein", 0.0)])
def test_kept_phase_integrates_to_one_minus_f(model, g):
    """(1 - f) p' has the moments chi_l - f (l < n): over the sphere it integrates to 1 - f, its first
    moment is chi_1 - f; isotropic scattering keeps all of it."""
    from forward.lights import Medium
    from forward.ordinates import delta_m_scaling, kept_phase, phase_moments
    from forward.phase import phase_function

    medium = Medium(torch.tensor(10.0, dtype=torch.float64), 0.99, g, model, 0.0)
    dm = delta_m_scaling(medium, 0.99, 4)
    mu, w = (torch.tensor(x, dtype=torch.float64) for x in np.polynomial.legendre.leggauss(64))
    kept = kept_phase(dm, mu)
    assert float(2 * math.pi * (kept * w).sum()) == pytest.approx(1 - float(dm.f), abs=1e-10)
    chi = phase_moments(medium, 4)
    assert float(2 * math.pi * (kept * mu * w).sum()) == pytest.approx(float(chi[1] - dm.f), abs=1e-10)
    if g == 0.0:
        assert torch.allclose(kept, phase_function(mu, 0.0, model, 0.0))


def test_sun_and_sky_solved_together_equal_the_separate_solves():
    """``sun_and_sky_ordinates_source`` solves the sun's beam and the sky's faces as channels of one
    right-hand side (one sweep per GMRES iteration): the same fields, and the same gradients in the
    extinction, as the sun's solve (``higher_order_source``) and the sky's (``sky_ordinates_source``)."""
    from forward.camera import PinholeCamera
    from forward.lights import ConstantSky
    from forward.metaballs import voxelize_metaballs
    from forward.orders import higher_order_source, sky_ordinates_source, sun_and_sky_ordinates_source
    from forward.render import RenderSettings
    from forward.transmittance import optical_depth_towards

    c, r, d, spec, _ = _two_ball_scene(8, 3)
    cam = PinholeCamera(torch.tensor([0.1, -2.0, 0.2], dtype=D), torch.zeros(3, dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, 3, 3)
    ext = (8.0 * voxelize_metaballs(c, r, d, spec)).requires_grad_()
    sun = torch.tensor([0.3, -0.2, 0.9], dtype=D)
    sun = sun / sun.norm()
    med = Medium(torch.tensor(8.0, dtype=D), 0.99, 0.8, "henyey_greenstein", 0.0)
    sky = ConstantSky(torch.tensor([0.2, 0.3, 0.5], dtype=D), torch.tensor([0.1, 0.08, 0.05], dtype=D))
    settings = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=3, ordinates_tol=1e-10,
                              ms_downsample=1, sky_elements=6)
    tau = optical_depth_towards(ext, spec, sun)
    sun_joint, sky_joint, colours, info = sun_and_sky_ordinates_source(ext, tau, spec, med, sun, sky, settings)
    sun_alone = higher_order_source(ext, tau, spec, med, sun, cam, settings)[0]["sun_ordinates"]
    sky_alone, colours_alone, _ = sky_ordinates_source(ext, spec, med, sky, settings)
    assert sky_joint.shape == sky_alone.shape and sky_joint.shape[0] == 2  # two shapes: sky and ground
    assert float(sun_alone.detach().abs().max()) > 1e-3 and float(sky_alone.detach().abs().max()) > 1e-3
    torch.testing.assert_close(sun_joint, sun_alone, rtol=1e-7, atol=1e-10)
    torch.testing.assert_close(sky_joint, sky_alone, rtol=1e-7, atol=1e-10)
    torch.testing.assert_close(colours, colours_alone)
    w1 = torch.linspace(0.5, 1.5, sun_alone.numel(), dtype=D).reshape(sun_alone.shape)
    w2 = torch.linspace(1.5, 0.2, sky_alone.numel(), dtype=D).reshape(sky_alone.shape)
    (g_joint,) = torch.autograd.grad((sun_joint * w1).sum() + (sky_joint * w2).sum(), ext, retain_graph=True)
    (g_alone,) = torch.autograd.grad((sun_alone * w1).sum() + (sky_alone * w2).sum(), ext)
    assert float(g_alone.abs().max()) > 0
    torch.testing.assert_close(g_joint, g_alone, rtol=1e-6, atol=1e-9)


def test_a_thick_column_gets_a_tighter_tolerance(monkeypatch):
    """GMRES stops on a relative residual that the bright upper cells dominate: through a tau-100
    slab (scaled column 48 at n = 4) a fixed 1e-3 ends 'converged' with the transmission far too
    dark (measured -76 %). The solve tightens its tolerance with the column (thick_column_tolerance),
    so the default 1e-3 now gives reflection and transmission within 5 % of DISORT (measured -3.3 %
    / +2.6 %); the failure itself is reproduced by calling the solve with the looser tolerance
    forced. A thin slab is solved at the tolerance asked for."""
    import sys
    from pathlib import Path

    import forward.ordinates as ordinates_module

    sys.path.insert(0, str(Path(__file__).parent))
    from forward.camera import PinholeCamera
    from forward.grid import slab_grid
    from forward.lights import ConstantSky, Sun
    from forward.render import RenderSettings, render

    from test_montecarlo import disort_radiance

    D = torch.float64
    med = Medium(torch.tensor(100.0, dtype=D), 0.99, 0.85, "henyey_greenstein", 0.0)
    sun = Sun(torch.tensor([0.0, 0.0, 1.0], dtype=D), torch.ones(3, dtype=D))
    ref, *_ = disort_radiance(100.0, 0.99, 0.85, 1.0, [1.0, -1.0], [-math.pi] * 2)
    grid = slab_grid(100, half=12.0, nxy=12, dtype=D)
    centre = torch.tensor([0.0, 0.0, 0.5], dtype=D)
    cams = [PinholeCamera(centre + torch.tensor([0.0, 0.0, s * 4.0], dtype=D), centre,
                          torch.tensor([0.0, 1.0, 0.0], dtype=D), 2.0, 3, 3) for s in (1, -1)]
    st = RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=4, ms_downsample=1)
    assert st.ordinates_tol == 1e-3

    def radiances():
        return [render(grid, med, sun, ConstantSky(torch.zeros(3, dtype=D)), c, st) for c in cams]

    default = radiances()
    solve = default[0].info["ordinates"]
    assert solve["scaled_column_optical_depth"] > 40 and solve["tol_requested"] == 1e-3
    assert solve["tol"] == pytest.approx(ordinates_module.THICK_TOL_FLOOR)
    for res, want in zip(default, ref, strict=True):
        assert abs(float(res.radiance[1, 1, 0]) / float(want) - 1) < 0.05, (float(res.radiance[1, 1, 0]), float(want))
    monkeypatch.setattr(ordinates_module, "thick_column_tolerance", lambda tol, column: tol)
    loose = radiances()  # the failure the tightening is for
    monkeypatch.undo()
    assert float(loose[1].radiance[1, 1, 0]) / float(ref[1]) - 1 < -0.3
    thin = Medium(torch.tensor(10.0, dtype=D), 0.99, 0.85, "henyey_greenstein", 0.0)
    res = render(slab_grid(16, half=3.0, nxy=6, dtype=D), thin, sun, ConstantSky(torch.zeros(3, dtype=D)), cams[0],
                 RenderSettings(multiple_scattering="discrete_ordinates", ordinates_n=4))
    assert res.info["ordinates"]["tol"] == 1e-3


def test_thick_column_tolerance_is_continuous_and_keeps_tighter_requests():
    from forward.ordinates import THICK_COLUMN, THICK_COLUMN_DECADE, THICK_TOL_FLOOR, thick_column_tolerance

    assert thick_column_tolerance(1e-3, THICK_COLUMN) == 1e-3
    assert thick_column_tolerance(1e-3, THICK_COLUMN + 1e-9) == pytest.approx(1e-3, rel=1e-6)
    assert thick_column_tolerance(1e-3, THICK_COLUMN + THICK_COLUMN_DECADE) == pytest.approx(1e-4)
    assert thick_column_tolerance(1e-3, 1e4) == THICK_TOL_FLOOR
    assert thick_column_tolerance(1e-7, 1e4) == 1e-7  # a tighter request (the uncertainties') is kept
    assert thick_column_tolerance(1e-7, 5.0) == 1e-7


@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_sky_enters_with_its_cells_energy(n):
    """The radiance entering along each direction is the sky's mean over the direction's cell, so a
    narrow bright feature between the nodes (a 25-degree cap, like the sun's aureole) enters with
    its energy; point samples at the nodes were 48 % low at n = 2 for this sky."""
    from forward.ordinates import boundary_source, quadrature, quadrature_cells

    axis = torch.tensor([0.3, -0.2, 0.75], dtype=torch.float64)
    axis = axis / axis.norm()
    cos_cap = math.cos(math.radians(25.0))

    def sky(d):
        return (0.05 + (d @ axis > cos_cap).double())[:, None]

    exact = 0.05 * 4 * math.pi + 2 * math.pi * (1 - cos_cap)
    dirs, w = quadrature(n)
    assert abs(float((w * boundary_source(sky, n)[:, 0]).sum()) / exact - 1) < 0.015
    if n == 2:
        assert abs(float((w * sky(-dirs)[:, 0]).sum()) / exact - 1) > 0.3
    # direction by direction: a smooth sky enters along d with its radiance looking back, towards -d
    # (a sky of radiance 1 + d . a would enter with 1 - d . a the other way round)
    a = torch.tensor([0.2, -0.3, 0.4], dtype=torch.float64)
    torch.testing.assert_close(boundary_source(lambda d: (1.0 + d @ a)[:, None], n)[:, 0], 1.0 - dirs @ a,
                               atol=0.1, rtol=0.0)  # the cells' centroids are not the nodes (n = 2: 0.07)
    cells = quadrature_cells(n)
    assert cells.shape == (2 * n * n, 64, 3)
    torch.testing.assert_close(cells.norm(dim=-1), torch.ones(cells.shape[:2], dtype=torch.float64))
    # each cell belongs to its node: the node is the nearest to the cell's mean direction
    mean = cells.mean(1)
    assert torch.equal((mean @ dirs.T).argmax(1), torch.arange(dirs.shape[0]))
