"""forward/first_order.py: exact line integrals of the trilinear field, the sun optical depth at
points, the closed-form segment factor, and their gradients (float64 gradcheck)."""

import math

import pytest
import torch

from forward.first_order import line_integral, one_minus_exp_over, segment_sun_factor, sun_optical_depth
from forward.grid import GridSpec, sample_grid
from forward.transmittance import optical_depth_towards

D = torch.float64


def _field(shape=(6, 5, 4), seed=0):
    g = torch.Generator().manual_seed(seed)
    spec = GridSpec((-1.0, -0.8, -0.5), (1.0, 0.7, 0.6), shape)
    return torch.rand(shape, generator=g, dtype=D) * 5.0, spec


def _brute(values, spec, start, direction, length, n=40001):
    t = torch.linspace(0.0, 1.0, n, dtype=D)
    out = []
    for s, L in zip(start, length, strict=True):
        pts = s + (t * L)[:, None] * direction
        f = sample_grid(values, spec, pts)
        out.append(torch.trapezoid(f, t * L))
    return torch.stack(out)


def test_line_integral_is_exact_for_the_trilinear_field():
    values, spec = _field()
    g = torch.Generator().manual_seed(1)
    start = torch.rand(12, 3, generator=g, dtype=D) * 1.6 - 0.8
    direction = torch.tensor([0.5, -0.3, 0.81], dtype=D)
    direction = direction / direction.norm()
    length = torch.rand(12, generator=g, dtype=D) * 1.5
    got = line_integral(values, spec, start, direction, length)
    ref = _brute(values, spec, start, direction, length)
    # the trapezoid reference itself is good to ~1e-8 here; a midpoint rule on 0.1 km steps is ~1e-2 off
    torch.testing.assert_close(got, ref, rtol=1e-7, atol=1e-7)


def test_line_integral_per_ray_directions_and_axis_aligned():
    values, spec = _field(seed=3)
    start = torch.tensor([[-0.9, 0.0, 0.0], [0.1, -0.7, 0.2], [0.0, 0.1, -0.45]], dtype=D)
    dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.4, math.sqrt(1 - 0.25)]], dtype=D)
    length = torch.tensor([1.7, 1.2, 0.9], dtype=D)
    got = line_integral(values, spec, start, dirs, length)
    ref = torch.stack([_brute(values, spec, start[i : i + 1], dirs[i], length[i : i + 1])[0] for i in range(3)])
    torch.testing.assert_close(got, ref, rtol=1e-7, atol=1e-7)


def test_line_integral_gradcheck():
    values, spec = _field((4, 3, 3), seed=5)
    start = torch.tensor([[-0.6, -0.3, -0.2], [0.2, 0.1, 0.0]], dtype=D, requires_grad=True)
    direction = torch.tensor([0.6, 0.2, 0.77], dtype=D, requires_grad=True)
    length = torch.tensor([0.9, 0.5], dtype=D, requires_grad=True)
    v = values.clone().requires_grad_()

    def fn(v, s, d, L):
        return line_integral(v, spec, s, d / d.norm(), L)

    assert torch.autograd.gradcheck(fn, (v, start, direction, length), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_sun_optical_depth_matches_a_fine_march():
    values, spec = _field((10, 9, 8), seed=7)
    sun = torch.tensor([0.4, -0.3, 0.866], dtype=D)
    sun = sun / sun.norm()
    tau_grid = optical_depth_towards(values, spec, sun)
    g = torch.Generator().manual_seed(2)
    pts = (torch.rand(20, 3, generator=g, dtype=D) * torch.tensor([1.6, 1.2, 0.8], dtype=D)
           + torch.tensor([-0.8, -0.6, -0.4], dtype=D))
    # a near part long enough to leave the box: then the result is the exact line integral to the face
    got = sun_optical_depth(pts, values, tau_grid, spec, sun, near_km=4.0)
    ref = _brute(values, spec, pts, sun, torch.full((20,), 4.0, dtype=D), n=80001)
    torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)
    # a short near part: exact part + interpolated far part, close to the truth (second order)
    short = sun_optical_depth(pts, values, tau_grid, spec, sun, near_km=0.3)
    rel = (short - ref).abs() / ref
    plain = (sample_grid(tau_grid, spec, pts, padding="border") - ref).abs() / ref
    print(f"mean rel error: near 0.3 km {float(rel.mean()):.4f}, interpolated only {float(plain.mean()):.4f}")
    assert float(rel.mean()) < 0.05 and float(rel.mean()) < float(plain.mean())  # (a random, rough field)


def test_segment_factor_closed_form_and_limits():
    # against direct quadrature of exp(-u) exp(-(tau0 + k u)) over u in [0, dtau], divided by (1 - e^-dtau)
    for dtau, t0, t1 in [(0.7, 1.0, 2.5), (2.0, 5.0, 0.5), (3.0, 40.0, 2.0), (1e-9, 0.3, 0.3 + 1e-9), (0.5, 1.0, 0.5)]:
        u = torch.linspace(0.0, dtau, 200001, dtype=D)
        k = (t1 - t0) / dtau
        ref = torch.trapezoid(torch.exp(-u - (t0 + k * u)), u) / (-math.expm1(-dtau))
        got = segment_sun_factor(torch.tensor(dtau, dtype=D), torch.tensor(t0, dtype=D), torch.tensor(t1, dtype=D))
        assert math.isfinite(float(got))
        assert float(got) == pytest.approx(float(ref), rel=1e-6), (dtau, t0, t1)
    # constant sun optical depth: exactly exp(-tau0)
    got = segment_sun_factor(torch.tensor(1.3, dtype=D), torch.tensor(2.0, dtype=D), torch.tensor(2.0 - 1.3, dtype=D))
    assert float(got) == pytest.approx(math.exp(-2.0) * 1.3 / -math.expm1(-1.3), rel=1e-12)
    assert float(one_minus_exp_over(torch.tensor(0.0, dtype=D))) == 1.0


def test_segment_factor_gradcheck():
    dtau = torch.tensor([0.3, 2.0, 1e-8, 0.9], dtype=D, requires_grad=True)
    t0 = torch.tensor([1.0, 4.0, 0.2, 3.0], dtype=D, requires_grad=True)
    t1 = torch.tensor([1.4, 1.0, 0.2, 3.0 - 0.9], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(segment_sun_factor, (dtau, t0, t1), eps=1e-7, atol=1e-8, rtol=1e-5)


def test_render_refines_and_stays_differentiable_in_thick_voxels():
    """A tiny thick cloud: the exact first order is used (refined points > 0), its float64 gradient
    in extinction and sun direction matches finite differences."""
    from forward.camera import PinholeCamera
    from forward.grid import DensityGrid
    from forward.lights import ConstantSky, Medium, Sun
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs
    from forward.render import RenderSettings, render

    c = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.1, 0.1]], dtype=D)
    r = torch.tensor([0.35, 0.25], dtype=D)
    d = torch.tensor([1.0, 0.8], dtype=D)
    spec = grid_spec_for_metaballs(c, r, 8)
    grid = DensityGrid(voxelize_metaballs(c, r, d, spec), spec)
    cam = PinholeCamera(torch.tensor([0.1, -2.0, 0.2], dtype=D), torch.zeros(3, dtype=D),
                        torch.tensor([0.0, 0.0, 1.0], dtype=D), 30.0, 4, 4)

    def fn(ext, sun_dir):
        res = render(grid, Medium(ext, 0.95, 0.7, "henyey_greenstein", 0.0),
                     Sun(sun_dir / sun_dir.norm(), torch.ones(3, dtype=D)),
                     ConstantSky(torch.zeros(3, dtype=D)), cam, RenderSettings(step_voxels=0.7))
        fn.info = res.info
        return res.components["sun_single"]

    ext = torch.tensor(25.0, dtype=D, requires_grad=True)
    sun = torch.tensor([0.4, -0.5, 0.77], dtype=D, requires_grad=True)
    fn(ext, sun)
    assert fn.info["first_order"]["refined_points"] > 0 and fn.info["first_order"]["refined_segments"] > 0
    assert torch.autograd.gradcheck(fn, (ext, sun), eps=1e-6, atol=1e-7, rtol=1e-4)
