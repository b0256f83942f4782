"""Sun / sky-element optical depth by the sheared slice sweep: exact cases, gradients, convergence."""

import math

import pytest
import torch

from forward.grid import GridSpec, sample_grid
from forward.metaballs import grid_spec_for_metaballs, metaball_optical_depth, voxelize_metaballs
from forward.transmittance import optical_depth_towards


def _exit_distance(centres, d, lo=0.0, hi=1.0):
    tmax = torch.full(centres.shape[:-1], 1e9, dtype=centres.dtype)
    for a in range(3):
        if d[a] > 0:
            tmax = torch.minimum(tmax, (hi - centres[..., a]) / d[a])
        elif d[a] < 0:
            tmax = torch.minimum(tmax, (lo - centres[..., a]) / d[a])
    return tmax


@pytest.mark.parametrize("d", [(0, 0, 1), (0, 0, -1), (-1, 0, 0), (1, 1, 1), (1, -1, 0), (-1, 1, -1)])
def test_axes_and_diagonals_are_exact_in_uniform_cube(d):
    spec = GridSpec((0, 0, 0), (1, 1, 1), (16, 16, 16))
    sigma = torch.full((16, 16, 16), 3.0, dtype=torch.float64)
    dv = torch.tensor(d, dtype=torch.float64)
    dv = dv / dv.norm()
    tau = optical_depth_towards(sigma, spec, dv)
    exact = 3.0 * _exit_distance(spec.voxel_centres(dtype=torch.float64), dv)
    assert torch.allclose(tau, exact, atol=1e-12)


def test_oblique_direction_converges_on_metaballs():
    c = torch.tensor([[0.0, 0.0, 0.0], [0.4, 0.3, 0.2]], dtype=torch.float64)
    r = torch.tensor([1.0, 0.7], dtype=torch.float64)
    dens = torch.tensor([1.0, 1.5], dtype=torch.float64)
    dv = torch.tensor([0.3, 0.2, 0.9], dtype=torch.float64)
    dv = dv / dv.norm()
    errors = []
    for res in (24, 48):
        spec = grid_spec_for_metaballs(c, r, res)
        sigma = 10 * voxelize_metaballs(c, r, dens, spec)
        tau = optical_depth_towards(sigma, spec, dv)
        cen = spec.voxel_centres(dtype=torch.float64).reshape(-1, 3)
        exact = 10 * metaball_optical_depth(cen, dv.expand_as(cen), c, r, dens).reshape(spec.shape)
        inside = sigma > 1
        errors.append(float(((tau - exact).abs()[inside] / exact[inside].clamp_min(0.5)).mean()))
    # measured 0.79 % / 0.16 % (the former bilinear sweep: 4.7 % / 2.2 %)
    assert errors[0] < 0.012 and errors[1] < 0.0025
    assert errors[1] < 0.35 * errors[0]  # second-order convergence


def test_gradcheck_extinction_and_direction():
    spec = GridSpec((0, 0, 0), (1, 1.2, 0.8), (4, 5, 6))
    x = torch.rand(4, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    d = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, d: optical_depth_towards(x, spec, d), (x, d))


def _slab(zenith_deg, h=1 / 16):
    """Plane-parallel slab tau = 2 over 1 km on cubic voxels (the trilinear field ramps over the half
    voxels at the top and bottom faces); sun in the x-z plane."""
    nz = round(1 / h)
    spec = GridSpec((-3, -3, -h), (3, 3, 1 + h), (round(6 / h), round(6 / h), nz + 2))
    sigma = torch.zeros(spec.shape, dtype=torch.float64)
    sigma[:, :, 1 : nz + 1] = 2.0
    z = math.radians(zenith_deg)
    d = torch.tensor([math.sin(z), 0.0, math.cos(z)], dtype=torch.float64)
    return spec, sigma, d


def _slab_exact(spec, sigma, d, n=20000):
    """Exact optical depth of the trilinear field at each z of the voxel centres (fine quadrature; the
    slab is x-independent, so one ray per z that exits through the top)."""
    zc = spec.axis_centres(2, dtype=torch.float64)
    length = (spec.upper[2] - zc) / d[2]
    u = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    s = u * length[:, None]
    pts = torch.stack([spec.lower[0] + 0.1 + s * d[0], torch.zeros_like(s), zc[:, None] + s * d[2]], -1)
    return sample_grid(sigma, spec, pts).sum(-1) * length / n


@pytest.mark.parametrize("zenith, mean_tol", [(60.0, 0.01), (75.0, 0.01), (0.0, 1e-6)])
def test_oblique_slab_has_no_diffusion_bias(zenith, mean_tol):
    # overhead: exact up to the quadrature. The former bilinear sweep: mean 6.3 % / 10.7 % too high
    # at 60 / 75 deg (max 42 % / 73 %)
    spec, sigma, d = _slab(zenith)
    tau = optical_depth_towards(sigma, spec, d)
    exact = _slab_exact(spec, sigma, d)
    xc = spec.axis_centres(0, dtype=torch.float64)
    interior = (xc > -2.5) & (xc < 3 - 1.1 * math.tan(math.radians(zenith)) - 0.2)  # rays exit at the top
    got, ref = tau[interior][:, :, 1:17], exact[1:17]
    rel = (got - ref).abs() / ref
    assert float(rel.mean()) < mean_tol  # measured 0.36 % / 0.45 %
    assert float(rel.max()) < max(0.2, mean_tol)  # the top voxel (smallest tau), measured 8.8 % / 12.6 %
    assert abs(float((got - ref).mean())) < 0.001 * float(ref.mean())  # unbiased (measured 1e-7 / 5e-6)


def test_slab_sun_transmittance_matches_plane_parallel():
    # exp(-tau) at the slab's voxel centres vs exp(-tau(z)) of the trilinear field, h = 1/16, 60 deg
    # (the quantity the first-order radiance weights; the former sweep: 5 % low radiance)
    spec, sigma, d = _slab(60.0)
    tau = optical_depth_towards(sigma, spec, d)
    exact = _slab_exact(spec, sigma, d)
    t_got = torch.exp(-tau[20:60, 40, 1:17])
    t_ref = torch.exp(-exact[1:17])
    assert float(((t_got.sum(-1) - t_ref.sum()) / t_ref.sum()).abs().max()) < 0.005  # measured 0.28 %


def test_whole_voxel_shifts_do_not_depend_on_requires_grad():
    spec = GridSpec((0, 0, 0), (1, 1, 1), (8, 8, 8))
    sigma = torch.rand(8, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for dv in [(1, 1, 1), (0, -1, 1), (0.0, 0.0, -1.0)]:
        d = torch.tensor(dv, dtype=torch.float64)
        d = d / d.norm()
        plain = optical_depth_towards(sigma, spec, d)
        with_grad = optical_depth_towards(sigma, spec, d.clone().requires_grad_())
        assert torch.allclose(plain, with_grad.detach(), atol=1e-12)


def test_continuous_and_nonnegative_across_whole_voxel_crossings():
    # k s crosses whole voxels for many slices as the direction turns: no jumps, never negative
    spec = GridSpec((0, 0, 0), (1, 1, 1), (12, 12, 12))
    sigma = torch.zeros(12, 12, 12, dtype=torch.float64)
    sigma[3:9, 3:9, 2:7] = 5.0  # sharp edges: Catmull-Rom overshoot must not make tau < 0
    prev = None
    for a in torch.linspace(0.30, 0.36, 61, dtype=torch.float64):
        d = torch.stack([a, 0.5 * a, torch.ones((), dtype=torch.float64)])
        tau = optical_depth_towards(sigma, spec, d / d.norm())
        assert float(tau.min()) >= 0.0
        if prev is not None:
            assert float((tau - prev).abs().max()) < 0.05
        prev = tau
