"""The diffusion solve for the orders >= 2 (forward/diffusion.py): the discrete operator, the fluxes
it balances, slab fluxes against the Monte Carlo reference, and per-ray view directions."""

from __future__ import annotations

import math

import pytest
import torch

from forward.camera import PinholeCamera
from forward.diffusion import (
    _face_coeff,
    _pad_axis,
    apply_operator,
    diffusion_source,
    evaluate_directional,
    face_fluxes,
    solve_diffusion,
)
from forward.grid import DensityGrid, GridSpec, slab_grid
from forward.lights import ConstantSky, Medium, Sun
from forward.montecarlo import slab_radiance
from forward.render import RenderSettings, render
from forward.transmittance import optical_depth_towards


def _random_problem(n=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    sigma = 5.0 + 20.0 * torch.rand(n, n, n, generator=gen, dtype=torch.float64)
    cloud = (torch.rand(n, n, n, generator=gen, dtype=torch.float64) > 0.25).double()
    D = 1.0 / (3.0 * 0.15 * sigma)
    sigma_a = 0.01 * sigma
    return D, sigma_a, cloud, (0.1, 0.12, 0.08), gen


def test_operator_is_symmetric_positive_definite():
    D, sa, cloud, h, gen = _random_problem()
    x = torch.randn(D.shape, generator=gen, dtype=torch.float64) * cloud
    y = torch.randn(D.shape, generator=gen, dtype=torch.float64) * cloud
    ax, ay = apply_operator(D, sa, x, h, cloud), apply_operator(D, sa, y, h, cloud)
    assert float((ax * y).sum()) == pytest.approx(float((x * ay).sum()), rel=1e-12)
    assert float((ax * x).sum()) > 0


def test_solution_conserves_energy_through_the_face_fluxes():
    """sum Q dV = sum sigma_a phi dV + the flux leaving through the cloud's boundary faces (Marshak):
    what the source puts in is absorbed or escapes, to the solver's tolerance."""
    D, sa, cloud, h, gen = _random_problem(seed=1)
    Q = torch.rand(D.shape, generator=gen, dtype=torch.float64) * cloud
    phi = solve_diffusion(D, sa, Q, h, cloud, max_iter=2000, tol=1e-12)
    dV = h[0] * h[1] * h[2]
    escaped = 0.0
    for axis in range(3):
        k = _face_coeff(D, cloud, axis, h[axis])  # (n_axis + 1) faces
        pp = _pad_axis(phi * cloud, axis)
        n = phi.shape[axis] + 1
        flux = -k * (pp.narrow(axis, 1, n) - pp.narrow(axis, 0, n)) / h[axis]
        # net outflow of every cell through its two faces on this axis, summed: only the boundary
        # faces (cloud to clear air) survive the telescoping sum
        out = (flux.narrow(axis, 1, phi.shape[axis]) - flux.narrow(axis, 0, phi.shape[axis])) * cloud
        escaped += float(out.sum()) * dV / h[axis]
    absorbed = float((sa * phi * cloud).sum()) * dV
    assert absorbed + escaped == pytest.approx(float(Q.sum()) * dV, rel=1e-8)
    assert escaped > 0 and absorbed > 0


def test_face_fluxes_at_a_clear_air_face_are_the_marshak_flux():
    """A cloud cell next to clear air loses phi / 2 (exactly 2 D phi / (4 D + h)) through that face;
    a central difference with phi = 0 outside would give D phi / h (several times more in the
    surface cells of a thick cloud)."""
    n, h = 6, 0.1
    cloud = torch.zeros(n, n, n, dtype=torch.float64)
    cloud[:, :, : n - 1] = 1.0  # clear air above z index n - 2
    D = torch.full((n, n, n), 0.2, dtype=torch.float64)
    phi = torch.ones(n, n, n, dtype=torch.float64) * cloud
    F = face_fluxes(D, phi, (h, h, h), cloud)
    top = F[2, 3, 3, n - 2]
    # the lower face of the top cell has no gradient (phi = 1 on both sides); the upper face carries
    # the Marshak flux; the cell value is the mean of the two
    assert float(top) == pytest.approx(0.5 * 2 * 0.2 / (4 * 0.2 + h), rel=1e-12)
    # no lateral flux away from the grid's side faces (which are Marshak faces too)
    assert float(F[0][1:-1].abs().max()) == 0.0 and float(F[1][:, 1:-1].abs().max()) == 0.0


# (tau, rel. tolerance of R, of T): measured R +2.6 % / T -7.6 % at tau 10, R +0.4 % / T +5.3 % at
# tau 30, R -19 % / T +21 % at tau 100 (6 optical depths per fine voxel: a resolution limit; 32 cells
# through the slab give R -3 %); MC 2-sigma ~ 1 %
@pytest.mark.parametrize("tau,tol_r,tol_t", [(10.0, 0.05, 0.10), (30.0, 0.05, 0.10), (100.0, 0.25, None)])
def test_slab_fluxes_match_monte_carlo(tau, tol_r, tol_t):
    """The diffusion's reflected and transmitted fluxes of orders >= 2 against the exact slab MC
    (albedo 0.99, HG g 0.85, sun at 60 deg), through the renderer's own path: h = 1/16 km, solved on
    the 2x coarser grid with the sun's similarity-scaled beam averaged as the scatterers see it
    (``downsample_seen_by_scatterers``). With a plain average of the transmittance the tau-100 slab
    reflected 109 % of the incident light."""
    from forward.orders import downsample, downsample_seen_by_scatterers

    mu0, albedo, g = 0.5, 0.99, 0.85
    mc = slab_radiance(tau, albedo, g, "henyey_greenstein", mu0, [0.5], [0.0], n_photons=20000, seed=11, max_order=4)
    R_mc = float(mc["reflectance_per_order"][2:].sum())
    T_mc = float(mc["transmittance_per_order"][2:].sum())
    # 6 km wide so that the slab's sides (Marshak faces) do not drain the centre column (the MC slab
    # is infinite)
    grid = slab_grid(16, half=3.0, nxy=32, dtype=torch.float64)
    sun = torch.tensor([math.sin(math.radians(60)), 0.0, mu0], dtype=torch.float64)
    ext = grid.values * tau
    tau_sun = optical_depth_towards(ext, grid.spec, sun)
    sc, cs = downsample(ext, grid.spec, 2)
    reduced = downsample_seen_by_scatterers(torch.exp(-(1 - albedo * g) * tau_sun), ext, grid.spec, 2)
    src, info = diffusion_source(sc, reduced, cs.spacing, albedo, g, source_is_reduced=True)
    phi = src[0] * 4 * math.pi / albedo  # back from the source channel
    Fz = src[3] * 4 * math.pi / (albedo * 3 * g)
    i = phi.shape[0] // 2
    col, fz = phi[i, i], Fz[i, i]
    nz, h = col.shape[0], cs.spacing[2]
    Dcol = 1 / (3 * (sc[i, i] * (1 - albedo * g)).clamp_min(0.03 / max(cs.spacing)))
    # Marshak flux out of the top and bottom faces (the slab fills the coarse column)
    R = float(2 * Dcol[nz - 1] * col[nz - 1] / (4 * Dcol[nz - 1] + h)) / mu0
    T = float(2 * Dcol[0] * col[0] / (4 * Dcol[0] + h)) / mu0
    print(f"tau {tau}: R {R:.4f} vs MC {R_mc:.4f} ({R / R_mc - 1:+.3f}), T {T:.4f} vs {T_mc:.4f} ({T / T_mc - 1:+.3f})")
    assert R == pytest.approx(R_mc, rel=tol_r), (R, R_mc)
    assert R < 1.0
    if tol_t is not None:
        assert T == pytest.approx(T_mc, rel=tol_t), (T, T_mc)
    # the cell-centred flux points out of the slab at both faces
    assert float(fz[nz - 1]) > 0 and float(fz[0]) < 0
    # the solve's own CG record, returned with the source (no class-level state)
    assert info["cg_residual"] < 1e-5 and info["cg_converged"] and info["cg_iterations"] > 0


def test_diffusion_uses_each_rays_own_direction():
    """A pixel at the edge of a 60 deg image gets the same orders >= 2 as the centre pixel of a narrow
    camera looking along that pixel's ray (the diffusion's source is kept as phi and the flux vector
    and evaluated per ray-march sample). Before, the central ray's direction was used for every
    pixel and the edges were 30-46 % off (docs/multiple-scattering.md)."""
    n = 24
    spec = GridSpec((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (n, n, n))
    c = spec.voxel_centres(dtype=torch.float64)
    r2 = ((c - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)) ** 2).sum(-1)
    dens = (1 - r2 / 0.8).clamp_min(0) ** 2
    grid = DensityGrid(dens, spec)
    med = Medium(20.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    sun = Sun(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    sky = ConstantSky(torch.zeros(3, dtype=torch.float64))
    pos = torch.tensor([0.0, -2.2, 1.0], dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    wide = PinholeCamera(pos, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), up, 60.0, 16, 16)
    st = RenderSettings(multiple_scattering="diffusion")
    out = render(grid, med, sun, sky, wide, st)
    _, dirs = wide.generate_rays()
    checked = 0
    for (i, j) in ((8, 3), (8, 12), (4, 8)):
        if float(out.alpha[i, j]) < 0.5:
            continue
        narrow = PinholeCamera(pos, pos + dirs[i, j].to(torch.float64), up, 1.0, 3, 3)
        ref = render(grid, med, sun, sky, narrow, st)
        a, b = float(out.components["sun_diffusion"][i, j].mean()), float(ref.components["sun_diffusion"][1, 1].mean())
        assert a == pytest.approx(b, rel=2e-3), (i, j, a, b)
        checked += 1
    assert checked >= 2
    # and the direction matters (this test would pass trivially otherwise): between the central ray
    # and the corner pixel's ray the source changes by more than 10 % somewhere in the cloud
    tau_sun = optical_depth_towards(grid.values * 20.0, spec, sun.direction / sun.direction.norm())
    src, _ = diffusion_source(grid.values * 20.0, torch.exp(-tau_sun), spec.spacing, 0.99, 0.85)
    s = src.movedim(0, -1)
    j_c = evaluate_directional(s, dirs[8, 8].to(torch.float64))
    j_e = evaluate_directional(s, dirs[0, 0].to(torch.float64))
    lit = j_c > 0.05 * j_c.max()
    assert float(((j_e - j_c).abs() / j_c)[lit].max()) > 0.1


def test_solve_gradients_and_second_derivatives():
    """float64 gradcheck of x = A(D, sigma_a)^-1 b in D, sigma_a and b, and gradgradcheck: the
    backward is itself differentiable (the fit's optimistix bridge takes JVPs by differentiating the
    backward), including several right-hand sides solved together."""
    n = 4
    gen = torch.Generator().manual_seed(3)
    cloud = torch.ones(n, n, n, dtype=torch.float64)
    cloud[0, 0, 0] = 0.0
    D = (0.05 + 0.1 * torch.rand(n, n, n, generator=gen, dtype=torch.float64)).requires_grad_(True)
    sa = (0.5 + torch.rand(n, n, n, generator=gen, dtype=torch.float64)).requires_grad_(True)
    b = (torch.rand(2, n, n, n, generator=gen, dtype=torch.float64) * cloud).requires_grad_(True)
    h = (0.1, 0.1, 0.1)
    w = torch.rand(2, n, n, n, generator=gen, dtype=torch.float64)

    def f(D, sa, b):
        return (w * solve_diffusion(D, sa, b, h, cloud, max_iter=500, tol=1e-13)).sum()

    assert torch.autograd.gradcheck(f, (D, sa, b), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradgradcheck(f, (D, sa, b), eps=1e-6, atol=1e-6)


def test_coarse_solve_keeps_the_fine_grid_thresholds():
    """ms_downsample changes the discretisation only: the clear-air threshold and the transport
    floor come from the density grid's spacing, so the cloud's diffuse light does not leak away
    through its thin edges on the coarse grid. (With the coarse grid's own spacing in them the
    cumulus's orders >= 2 were 12 % darker at ms_downsample 2 than at 1.)"""
    n = 32
    spec = GridSpec((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (n, n, n))
    c = spec.voxel_centres(dtype=torch.float64)
    r2 = ((c - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)) ** 2).sum(-1)
    grid = DensityGrid((1 - r2 / 0.8).clamp_min(0) ** 3, spec)  # soft edges, like metaballs
    med = Medium(30.0, 0.99, 0.85, "henyey_greenstein", 0.0)
    sun = Sun(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    sky = ConstantSky(torch.zeros(3, dtype=torch.float64))
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    cam = PinholeCamera(torch.tensor([0.0, -4.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                        up, 30.0, 12, 12)
    vals = []
    for ds in (1, 2):
        out = render(grid, med, sun, sky, cam, RenderSettings(multiple_scattering="diffusion", ms_downsample=ds))
        m = out.alpha > 0.5
        vals.append(float(out.components["sun_diffusion"].mean(-1)[m].mean()))
    assert vals[1] == pytest.approx(vals[0], rel=0.05), vals
