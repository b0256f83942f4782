"""The renderer runs on the device of its inputs: every path (single scattering, sky elements with
the per-pixel view grid, the diffusion, the ordinates) on CPU here and on CUDA where present
(skipped without a GPU). The CPU run is the reference of the CUDA one."""

import dataclasses

import pytest
import torch

from cloudfit.presets import preset
from cloudfit.scene import build_scene, parse_scene
from forward.render import render

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]


def _scene(device):
    d = preset("cumulus")
    d["density"]["resolution"] = 24
    d["camera"]["width"] = d["camera"]["height"] = 12
    return build_scene(parse_scene(d), device=device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("method, sky_elements", [("none", 6), ("diffusion", 6), ("discrete_ordinates", 6)])
def test_render_on_device(device, method, sky_elements):
    sc = _scene(device)
    st = dataclasses.replace(sc.settings, multiple_scattering=method, sky_elements=sky_elements, ordinates_n=2)
    res = render(sc.density, sc.medium, sc.sun, sc.sky, sc.camera, st)
    assert res.radiance.device.type == device
    assert bool(torch.isfinite(res.radiance).all()) and float(res.radiance.max()) > 0
    if device != "cpu":
        ref_sc = _scene("cpu")
        ref = render(ref_sc.density, ref_sc.medium, ref_sc.sun, ref_sc.sky, ref_sc.camera, st)
        torch.testing.assert_close(res.radiance.cpu(), ref.radiance, rtol=1e-3, atol=1e-5)
