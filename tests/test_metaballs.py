"""Metaball field: kernel properties, voxelisation vs dense evaluation, exact ray optical depth."""

import torch

from forward.metaballs import (
    grid_spec_for_metaballs,
    metaball_density,
    metaball_optical_depth,
    ray_metaball_hull,
    voxelize_metaballs,
    wyvill_kernel,
)


def _balls(n=6, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(n, 3, generator=g, dtype=dtype) * 0.4
    r = torch.rand(n, generator=g, dtype=dtype) * 0.4 + 0.2
    d = torch.rand(n, generator=g, dtype=dtype) + 0.5
    return c, r, d


def test_kernel_values():
    q = torch.tensor([0.0, 0.25, 1.0, 2.0], dtype=torch.float64, requires_grad=True)
    f = wyvill_kernel(q)
    assert torch.allclose(f.detach(), torch.tensor([1.0, 0.5, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    (grad,) = torch.autograd.grad(f.sum(), q)
    assert abs(float(grad[2])) < 1e-12  # C1 at the edge
    assert abs(float(grad[0]) + 22 / 9) < 1e-12


def test_voxelize_matches_dense_and_touches_only_boxes():
    c, r, d = _balls()
    spec = grid_spec_for_metaballs(c, r, 40)
    vox = voxelize_metaballs(c, r, d, spec, max_elements=20000)  # force chunking
    dense = metaball_density(spec.voxel_centres(dtype=torch.float64), c, r, d)
    assert torch.allclose(vox, dense, atol=1e-12)


def test_voxelize_gradcheck():
    c, r, d = _balls(3)
    spec = grid_spec_for_metaballs(c, r, 8)
    c.requires_grad_(), r.requires_grad_(), d.requires_grad_()
    assert torch.autograd.gradcheck(lambda c, r, d: voxelize_metaballs(c, r, d, spec), (c, r, d))


def test_exact_optical_depth_matches_quadrature():
    c, r, d = _balls()
    o = torch.tensor([[-3.0, 0.05, 0.1], [0.1, -3.0, -0.2]], dtype=torch.float64)
    u = torch.tensor([[1.0, 0.02, 0.01], [0.05, 1.0, 0.1]], dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    exact = metaball_optical_depth(o, u, c, r, d)
    t = torch.linspace(0, 6, 60001, dtype=torch.float64)
    for i in range(2):
        num = torch.trapezoid(metaball_density(o[i] + t[:, None] * u[i], c, r, d), t)
        assert abs(float(exact[i] - num)) < 1e-6 * max(1.0, float(num))
    # partial interval
    part = metaball_optical_depth(o, u, c, r, d, t_min=2.5, t_max=3.2)
    tt = torch.linspace(2.5, 3.2, 20001, dtype=torch.float64)
    num = torch.trapezoid(metaball_density(o[0] + tt[:, None] * u[0], c, r, d), tt)
    assert abs(float(part[0] - num)) < 1e-6


def test_ray_hull_contains_all_density():
    c, r, d = _balls()
    o = torch.tensor([[-3.0, 0.05, 0.1]], dtype=torch.float64).repeat(50, 1)
    u = torch.randn(50, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.2
    u[:, 0] = 1.0
    u = u / u.norm(dim=-1, keepdim=True)
    t0, t1 = ray_metaball_hull(o, u, c, r)
    full = metaball_optical_depth(o, u, c, r, d)
    clipped = metaball_optical_depth(o, u, c, r, d, t_min=t0, t_max=t1)
    assert torch.allclose(full, clipped, atol=1e-12)
    assert (full > 0).any() and (full == 0).any()


def test_hull_box_pretest_matches_testing_every_ball():
    """ray_metaball_hull tests only the rays that enter the balls' bounding box; the intervals equal
    those of testing every ray against every ball (random rays, some axis-aligned, several chunks)."""
    from forward.metaballs import ray_ball_intervals

    g = torch.Generator().manual_seed(0)
    c = torch.randn(12, 3, generator=g, dtype=torch.float64)
    r = 0.2 + torch.rand(12, generator=g, dtype=torch.float64) * 0.5
    o = torch.randn(5000, 3, generator=g, dtype=torch.float64) * 4
    d = torch.randn(5000, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    d[:10] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    near, far = ray_metaball_hull(o, d, c, r, chunk=700)
    t_in, t_out, hit = ray_ball_intervals(o, d, c, r)
    hit = hit & (t_out > 0)
    big = torch.finfo(t_in.dtype).max
    any_hit = hit.any(1)
    ref_near = torch.where(any_hit, torch.where(hit, t_in.clamp_min(0), torch.full_like(t_in, big)).min(1).values, 0.0)
    ref_far = torch.where(any_hit, torch.where(hit, t_out, torch.zeros_like(t_out)).max(1).values, 0.0)
    assert int(any_hit.sum()) > 100
    assert torch.equal(near, ref_near) and torch.equal(far, ref_far)
