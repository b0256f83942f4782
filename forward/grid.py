"""Regular voxel grids in world space (km) and trilinear sampling.

A grid covers the axis-aligned box ``[lower, upper]``; voxel ``[ix, iy, iz]`` has its centre at
``lower + (i + 0.5) * spacing``. Values outside the box are 0 (density) unless a padding mode says
otherwise. Sampling uses ``torch.nn.functional.grid_sample`` with ``align_corners=False``, whose
convention is exactly this one, so it is differentiable in both the values and the points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F

from forward.types import Float, Points, Tensor, Volume

Vec3 = tuple[float, float, float]  # a point or an extent (km) along x, y, z
Shape3 = tuple[int, int, int]  # voxels along x, y, z


@dataclass(frozen=True)
class GridSpec:
    """Box ``[lower, upper]`` (km) split into ``shape = (nx, ny, nz)`` voxels."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if len(self.lower) != 3 or len(self.upper) != 3 or len(self.shape) != 3:
            raise ValueError("GridSpec needs 3 values each for lower, upper and shape")
        for a, b in zip(self.lower, self.upper, strict=True):
            if not b > a:
                raise ValueError(f"GridSpec upper {self.upper} must exceed lower {self.lower} on every axis")
        if min(self.shape) < 1:
            raise ValueError(f"GridSpec shape must be positive, got {self.shape}")

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Voxel edge lengths (km) along x, y, z."""
        return cast(Vec3, tuple((u - l) / n for l, u, n in zip(self.lower, self.upper, self.shape, strict=True)))

    @property
    def num_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    def axis_centres(self, axis: int, device=None, dtype=torch.float32) -> Float[Tensor, " n"]:
        """Voxel-centre coordinates along one axis, shape (n_axis,)."""
        h = self.spacing[axis]
        return self.lower[axis] + (torch.arange(self.shape[axis], device=device, dtype=dtype) + 0.5) * h

    def voxel_centres(self, device=None, dtype=torch.float32) -> Float[Tensor, "nx ny nz 3"]:
        """World positions of all voxel centres, shape (nx, ny, nz, 3)."""
        axes = [self.axis_centres(a, device, dtype) for a in range(3)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)

    def to_normalized(self, points: Points) -> Float[Tensor, "*batch 3"]:
        """World points (..., 3) -> grid_sample coordinates in [-1, 1], last axis ordered (z, y, x)."""
        lo = torch.tensor(self.lower, dtype=points.dtype, device=points.device)
        hi = torch.tensor(self.upper, dtype=points.dtype, device=points.device)
        return ((points - lo) / (hi - lo) * 2.0 - 1.0).flip(-1)


@dataclass
class DensityGrid:
    """Cloud density (dimensionless, scaled to extinction by the medium) on a ``GridSpec``.

    ``values`` has shape (nx, ny, nz); a tensor with ``requires_grad`` there gives gradients with
    respect to the density of every voxel."""

    values: Volume
    spec: GridSpec

    def __post_init__(self) -> None:
        if tuple(self.values.shape) != tuple(self.spec.shape):
            raise ValueError(f"density grid values have shape {tuple(self.values.shape)}, spec says {self.spec.shape}")


def sample_grid(values: Volume | Float[Tensor, "C nx ny nz"], spec: GridSpec, points: Points,
                padding: str = "zeros") -> Float[Tensor, "*batch"] | Float[Tensor, "*batch C"]:
    """Trilinear interpolation of voxel values at world points.

    Args:
        values: (nx, ny, nz) or (C, nx, ny, nz) voxel values.
        spec: the grid's geometry.
        points: (..., 3) world positions (km).
        padding: ``"zeros"`` (outside is 0) or ``"border"`` (outside takes the nearest face value).
    Returns:
        (...) for a single-channel grid, (..., C) for a multi-channel one.
    """
    single = values.dim() == 3
    vol = values[None, None] if single else values[None]
    lead = points.shape[:-1]
    coords = spec.to_normalized(points).reshape(1, 1, 1, -1, 3).to(vol.dtype)
    out = F.grid_sample(vol, coords, mode="bilinear", padding_mode=padding, align_corners=False)
    out = out.reshape(vol.shape[1], -1)
    return out[0].reshape(lead) if single else out.t().reshape(*lead, vol.shape[1])


def slab_grid(nz: int = 16, half: float = 1.5, nxy: int | None = None, dtype=torch.float32) -> DensityGrid:
    """A homogeneous slab of density 1, 1 km thick (z in [0, 1] km) and 2 x ``half`` km wide, on ``nz``
    cells through its thickness with one empty cell layer below and above; ``nxy`` cells across
    (default: square voxels). The renderer's counterpart of the plane-parallel Monte Carlo slab
    (``forward.montecarlo.slab_radiance``), used by the multiple-scattering tests and experiments."""
    hz = 1.0 / nz
    nxy = int(round(2 * half / hz)) if nxy is None else int(nxy)
    spec = GridSpec((-half, -half, -hz), (half, half, 1 + hz), (nxy, nxy, nz + 2))
    v = torch.zeros(spec.shape, dtype=dtype)
    v[:, :, 1 : 1 + nz] = 1.0
    return DensityGrid(v, spec)


def trilinear_corners(spec: GridSpec, points: Points) -> tuple[Tensor, Tensor]:
    """The 8 voxels and trilinear weights that ``sample_grid`` (zero padding) uses at each point:
    flat voxel indices (S, 8) (int64, x-major like ``values.reshape(-1)``) and weights (S, 8), 0 for
    corners outside the grid (their index is clamped to a valid one). Not differentiable in the
    points. With these, fields stored channels-last (V, ...) are sampled by gathering whole rows,
    which is several times faster than ``grid_sample`` for many channels."""
    p = points.reshape(-1, 3).detach()
    lo = torch.tensor(spec.lower, dtype=p.dtype, device=p.device)
    h = torch.tensor(spec.spacing, dtype=p.dtype, device=p.device)
    n = torch.tensor(spec.shape, device=p.device)
    u = (p - lo) / h - 0.5
    i0 = torch.floor(u)
    f = u - i0
    i0 = i0.long()
    idx = []
    wts = []
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                off = torch.tensor([cx, cy, cz], device=p.device)
                i = i0 + off
                inside = ((i >= 0) & (i < n)).all(-1)
                w = torch.where(off.bool(), f, 1 - f).prod(-1) * inside.to(p.dtype)
                ic = torch.minimum(i.clamp_min(0), n - 1)
                idx.append((ic[:, 0] * n[1] + ic[:, 1]) * n[2] + ic[:, 2])
                wts.append(w)
    return torch.stack(idx, 1), torch.stack(wts, 1)
