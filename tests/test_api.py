"""The public API: cloudfit.render(Scene) equals the internal path with the ray hull, overrides are
validated, and gradients with respect to g and the density match central differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import cloudfit
from cloudfit.errors import CloudfitInputError
from forward.render import render as forward_render


@pytest.fixture(scope="module")
def small():
    return cloudfit.Scene.from_preset("cumulus").with_camera(width=24, height=18).with_render(first_order="midpoint")


def test_render_equals_the_internal_path_with_the_hull(small):
    res = cloudfit.render(small)
    st = small.tensors()
    ref = forward_render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, st.ray_hull())
    assert res.numpy().shape == (18, 24, 3)
    np.testing.assert_allclose(res.numpy(), ref.radiance.double().numpy(), rtol=0, atol=0)
    assert float(res.alpha.max()) > 0.5  # the cloud is in view


def test_overrides_are_validated(small):
    with pytest.raises(CloudfitInputError, match="multiple_scattering"):
        cloudfit.render(small, multiple_scattering="everything")
    with pytest.raises(CloudfitInputError, match="width"):
        small.with_camera(width=0)
    with pytest.raises(CloudfitInputError, match="density"):
        cloudfit.render(small, density=torch.zeros(3, 3, 3))
    s2 = small.with_sun(elevation_deg=10.0, azimuth_deg=20.0)
    assert s2.config.sun.elevation_deg == 10.0 and small.config.sun.elevation_deg != 10.0  # a copy


def test_gradients_match_central_differences(small):
    kw = dict(dtype=torch.float64, multiple_scattering="diffusion")
    g = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    cloudfit.render(small, g=g, **kw).radiance.mean().backward()
    h = 1e-4
    fd = (float(cloudfit.render(small, g=0.8 + h, **kw).radiance.mean())
          - float(cloudfit.render(small, g=0.8 - h, **kw).radiance.mean())) / (2 * h)
    assert float(g.grad) == pytest.approx(fd, rel=1e-4)
    d0 = small.tensors(dtype=torch.float64).density.values.clone()
    d = d0.clone().requires_grad_(True)
    cloudfit.render(small, density=d, dtype=torch.float64).radiance.sum().backward()
    # the most visible voxel inside the cloud (at a zero-density voxel a central difference sees the
    # renderer's clamp at 0 and halves the derivative)
    score = d.grad.abs() * (d0 > 0.1 * d0.max())
    i = tuple(int(x) for x in np.unravel_index(int(score.argmax()), d0.shape))
    dp, dm = d0.clone(), d0.clone()
    dp[i] += 1e-4
    dm[i] -= 1e-4
    fd = (float(cloudfit.render(small, density=dp, dtype=torch.float64).radiance.sum())
          - float(cloudfit.render(small, density=dm, dtype=torch.float64).radiance.sum())) / 2e-4
    assert float(d.grad[i]) == pytest.approx(fd, rel=1e-4)
