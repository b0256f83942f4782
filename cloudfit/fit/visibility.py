"""How deep inside a cloud each voxel sits as seen from the views: the part of a 3-D retrieval the
images can check and the part they cannot.

A view sees a voxel through the optical depth between the camera and it. Single scattering from a
voxel reaches the camera attenuated by exp(-tau_view); behind a few optical depths from every view
a voxel's density reaches the images only through the diffuse light, which carries the column's
amount but little of how it is distributed along the column. ``view_optical_depth`` gives, per voxel
centre, the smallest over the views of that optical depth, in a given extinction field: in the fitted
field it is what the fitter can state without the truth (``hidden_fraction``: how much of the
cloud lies beyond ``tau_max`` from every view); in the true field it splits a tomography error into
the voxels the views saw and those they did not (``split_error``).

Measured on the tomography targets: docs/fitting.md ("A start from the views' visual hull, and where
the 3-D error sits").
"""

from __future__ import annotations

import numpy as np
import torch

from forward.grid import GridSpec, sample_grid


def _box_exit(points: torch.Tensor, direction: torch.Tensor, spec: GridSpec) -> torch.Tensor:
    """(N,) distance from each point (N, 3) inside the box along ``direction`` (N, 3) (unit) to the
    box's boundary (slab method; a zero component never limits)."""
    lo = torch.tensor(spec.lower, dtype=points.dtype)
    hi = torch.tensor(spec.upper, dtype=points.dtype)
    big = torch.full_like(points, float("inf"))
    pos = direction > 1e-12
    neg = direction < -1e-12
    safe = torch.where(pos | neg, direction, torch.ones_like(direction))
    t = torch.where(pos, (hi - points) / safe, torch.where(neg, (lo - points) / safe, big))
    return t.min(-1).values.clamp_min(0.0)


def view_optical_depth(extinction: torch.Tensor, spec: GridSpec, cameras: list, samples: int | None = None,
                       chunk: int = 4096) -> torch.Tensor:
    """Per voxel centre, the smallest over the cameras of the optical depth from the camera to it.

    extinction: (nx, ny, nz) extinction coefficient (1/km) on ``spec``; cameras: ``PinholeCamera``s
    (their positions are used; the field is zero outside the box, so only the path inside it counts);
    samples: midpoint samples along each path inside the box (default 1 per voxel of the box's
    longest axis). Returns (nx, ny, nz) float64, dimensionless; not differentiable (a diagnostic).
    """
    ext = extinction.detach().to(torch.float64).cpu()
    pts = spec.voxel_centres(dtype=torch.float64).reshape(-1, 3)
    n = int(samples or max(spec.shape))
    best = torch.full((pts.shape[0],), float("inf"), dtype=torch.float64)
    frac = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    for cam in cameras:
        position = cam.position.detach().cpu().double()
        for a in range(0, pts.shape[0], chunk):
            p = pts[a:a + chunk]
            to_cam = position - p
            dist = to_cam.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            u = to_cam / dist
            length = torch.minimum(_box_exit(p, u, spec), dist[:, 0])
            s = p[:, None, :] + (frac[None, :, None] * length[:, None, None]) * u[:, None, :]
            tau = sample_grid(ext, spec, s).sum(-1) * (length / n)
            best[a:a + chunk] = torch.minimum(best[a:a + chunk], tau)
    return best.reshape(spec.shape)


def hidden_fraction(extinction: torch.Tensor, tau_view: torch.Tensor, tau_max: float = 5.0) -> float:
    """Fraction of the cloud's integrated extinction in voxels deeper than ``tau_max`` from every view."""
    e = extinction.detach().to(torch.float64).cpu()
    total = float(e.sum())
    return float(e[tau_view > tau_max].sum()) / total if total > 0 else 0.0


def split_error(fitted: torch.Tensor, true: torch.Tensor, tau_view: torch.Tensor,
                edges: tuple = (0.0, 1.0, 3.0, 5.0, 10.0, float("inf"))) -> list[dict]:
    """The fitted extinction field against the truth's (both (nx, ny, nz), 1/km, on one grid), in bins
    of ``tau_view`` (the views' optical depth to each voxel, usually in the true field): per bin, over
    the voxels where either field is non-zero, dict(lo, hi, voxels, true_share = the bin's share of
    the true cloud's integrated extinction, rel_rmse = ||fit - true|| / ||true|| in the bin, bias =
    sum(fit - true) / sum(true) in the bin, error_share = the bin's share of the whole squared error)."""
    f = fitted.detach().to(torch.float64).cpu().numpy()
    t = true.detach().to(torch.float64).cpu().numpy()
    tv = tau_view.detach().cpu().numpy()
    either = (f > 0) | (t > 0)
    err2 = float(((f - t) ** 2)[either].sum())
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = either & (tv >= lo) & (tv < hi)
        tn = float(np.sqrt((t[m] ** 2).sum()))
        rows.append(dict(lo=float(lo), hi=float(hi), voxels=int(m.sum()),
                         true_share=float(t[m].sum() / max(t.sum(), 1e-30)),
                         rel_rmse=float(np.sqrt(((f[m] - t[m]) ** 2).sum()) / tn) if tn > 0 else float("nan"),
                         bias=float((f[m] - t[m]).sum() / t[m].sum()) if t[m].sum() > 0 else float("nan"),
                         error_share=float(((f[m] - t[m]) ** 2).sum() / err2) if err2 > 0 else 0.0))
    return rows


__all__ = ["view_optical_depth", "hidden_fraction", "split_error"]
