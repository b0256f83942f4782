"""Sun / sky-element optical depth by slice sweep: exact cases, gradients, convergence."""

import pytest
import torch

from forward.grid import GridSpec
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
    assert errors[0] < 0.08 and errors[1] < 0.04
    assert errors[1] < 0.65 * errors[0]  # first-order convergence


def test_gradcheck_extinction_and_direction():
    spec = GridSpec((0, 0, 0), (1, 1.2, 0.8), (4, 5, 6))
    x = torch.rand(4, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    d = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, d: optical_depth_towards(x, spec, d), (x, d))
