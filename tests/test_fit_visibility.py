"""How deep each voxel sits from the views (cloudfit.fit.visibility): optical depths against the
analytic ones of a uniform block, the hidden fraction, the error split by depth, and the fit's report."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cloudfit.fit.visibility import hidden_fraction, split_error, view_optical_depth
from forward.camera import PinholeCamera
from forward.grid import GridSpec


def _camera(x: float) -> PinholeCamera:
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    return PinholeCamera(t([x, 0.0, 0.0]), t([0.0, 0.0, 0.0]), t([0.0, 0.0, 1.0]), 10.0, 8, 8)


def _block(n: int = 20, margin: int = 3, k: float = 7.0):
    """A cube of side 2 km on n^3 voxels, extinction k (1/km) except ``margin`` empty voxels around."""
    spec = GridSpec((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), (n, n, n))
    ext = torch.zeros(n, n, n, dtype=torch.float64)
    ext[margin:-margin, margin:-margin, margin:-margin] = k
    return spec, ext


def test_optical_depth_to_a_camera_grows_by_k_h_per_voxel_inside_a_uniform_block():
    """Camera 1000 km away on +x: between two voxel centres inside the uniform part the optical depth
    differs by k x their distance (the ramp at the block's face is common to both paths)."""
    spec, ext = _block()
    h, k = spec.spacing[0], 7.0
    tau = view_optical_depth(ext, spec, [_camera(1000.0)], samples=800)
    line = tau[:, 10, 10]
    steps = (line[4:15] - line[5:16]).numpy()  # voxels 4..15 lie in the constant part
    assert steps == pytest.approx(np.full(11, k * h), rel=2e-3)
    assert float(tau[-1, 10, 10]) == pytest.approx(0.0, abs=1e-12)  # the empty margin facing the camera


def test_the_nearest_of_two_views_counts_and_the_hidden_fraction_follows():
    """Cameras on +x and -x: each voxel takes the smaller depth, so the depths are mirror-symmetric
    in x; the hidden fraction is the share of the block's columns beyond tau_max, counted by hand."""
    spec, ext = _block()
    tau = view_optical_depth(ext, spec, [_camera(1000.0), _camera(-1000.0)], samples=400)
    assert torch.allclose(tau, tau.flip(0), atol=1e-6)
    inside = ext > 0
    # the deepest voxels (centres at x = +-0.05 km): 0.6 km of the constant part to the face's last centre
    # (x = 0.65), then the trilinear ramp to zero over one voxel (k h / 2)
    assert float(tau[inside].max()) == pytest.approx(7.0 * 0.6 + 7.0 * 0.05, rel=1e-3)
    # the depth depends on x alone: voxel i (centre x_i = -0.95 + 0.1 i) of the 14 uniform columns (i = 3..16)
    # lies k (0.7 - |x_i|) from the nearer face; beyond tau 1: i = 4..15 (12 of 14), beyond tau 3: i = 7..12 (6)
    assert hidden_fraction(ext, tau, 1.0) == pytest.approx(12 / 14, rel=1e-9)
    assert hidden_fraction(ext, tau, 3.0) == pytest.approx(6 / 14, rel=1e-9)
    assert hidden_fraction(torch.zeros_like(ext), tau) == 0.0


def test_split_error_bins_the_relative_error_and_bias_by_depth():
    spec, true = _block()
    tau = view_optical_depth(true, spec, [_camera(1000.0)], samples=200)
    exact = split_error(true.clone(), true, tau)
    assert all(r["rel_rmse"] == 0.0 and r["bias"] == 0.0 for r in exact if r["voxels"])
    deep = true.clone()
    deep[tau >= 5.0] *= 2.0  # the hidden part twice too dense, the rest exact
    rows = split_error(deep, true, tau)
    for r in rows:
        if r["voxels"] == 0 or r["true_share"] == 0.0:
            continue
        if r["lo"] >= 5.0:
            assert r["bias"] == pytest.approx(1.0) and r["rel_rmse"] == pytest.approx(1.0)
        else:
            assert r["bias"] == 0.0 and r["error_share"] == 0.0
    assert sum(r["error_share"] for r in rows) == pytest.approx(1.0)
    assert sum(r["true_share"] for r in rows) == pytest.approx(1.0)
