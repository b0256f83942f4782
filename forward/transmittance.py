"""Optical depth from every voxel towards a direction (the sun, a sky element), in O(voxels).

The paper stores at each voxel the attenuation towards the sun and, for sky light, towards K/2 sky
directions along the grid's principal and diagonal axes (section 3.5, the t / t_d trick). We compute
all of them with one **slice sweep**: choose the grid axis most aligned with the direction, start at
the slice nearest the light and step slice by slice away from it. The optical depth at a voxel centre
of slice k equals the optical depth at the point one slice closer to the light along the direction
(a bilinear lookup in slice k-1, which is exact when the lateral shift is a whole number of voxels,
i.e. along axes and diagonals of cubic voxels) plus the extinction integral over the segment between
them (trapezoid rule). Outside the grid the optical depth is 0 (no cloud there). Every step is a
differentiable tensor operation over one slice, so the cost is O(voxels) and the memory O(voxels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from forward.grid import GridSpec


def _lateral_lookup(slice_values: torch.Tensor, shift: torch.Tensor, exact_integer: bool) -> torch.Tensor:
    """Values of a 2-D slice (n1, n2) at every voxel centre shifted by ``shift`` (2,) voxels,
    bilinear, zero outside. With ``exact_integer`` (a whole-voxel shift that needs no gradient) the
    lookup is done by exact padding and slicing."""
    n1, n2 = slice_values.shape
    if exact_integer:
        s1, s2 = (int(round(float(v))) for v in shift)
        padded = F.pad(slice_values, (abs(s2), abs(s2), abs(s1), abs(s1)))
        return padded[abs(s1) + s1 : abs(s1) + s1 + n1, abs(s2) + s2 : abs(s2) + s2 + n2]
    dev, dt = slice_values.device, slice_values.dtype
    i = torch.arange(n1, device=dev, dtype=dt) + shift[0]
    j = torch.arange(n2, device=dev, dtype=dt) + shift[1]
    # grid_sample coordinates (align_corners=False); the last coordinate indexes the last dim
    gy = (2.0 * i + 1.0) / n1 - 1.0
    gx = (2.0 * j + 1.0) / n2 - 1.0
    grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), -1)[None]
    out = F.grid_sample(slice_values[None, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[0, 0]


def optical_depth_towards(extinction: torch.Tensor, spec: GridSpec, direction: torch.Tensor | tuple) -> torch.Tensor:
    """Optical depth (dimensionless) from each voxel centre to the grid boundary along ``direction``.

    Differentiable in ``extinction`` and in ``direction`` (through the lateral shift and the segment
    length).

    Args:
        extinction: (nx, ny, nz) extinction coefficient at voxel centres, km^-1.
        spec: the grid geometry (km).
        direction: unit vector (3,) pointing from the voxel towards the light (e.g. the sun).
    Returns:
        (nx, ny, nz) optical depth; transmittance is ``exp(-result)``.
    """
    d = torch.as_tensor(direction, dtype=extinction.dtype, device=extinction.device)
    d = d / d.norm()
    h = spec.spacing
    dv = [float(x) for x in d.detach().cpu()]
    steps = [abs(dv[a]) / h[a] for a in range(3)]
    axis = max(range(3), key=lambda a: steps[a])
    if steps[axis] == 0.0:
        raise ValueError(f"direction {dv} has no component along any axis")
    others = [a for a in range(3) if a != axis]
    perm = [axis] + others
    sigma = extinction.permute(*perm)
    n = sigma.shape[0]
    # one slice towards the light is a move of t km along the direction
    t = h[axis] / d[axis].abs()
    shift = torch.stack([d[others[0]] * t / h[others[0]], d[others[1]] * t / h[others[1]]])
    shift_values = [float(v) for v in shift.detach().cpu()]
    exact = (not d.requires_grad) and all(abs(v - round(v)) < 1e-9 for v in shift_values)
    order = range(n - 1, -1, -1) if dv[axis] > 0 else range(n)
    slices: list[torch.Tensor | None] = [None] * n
    prev_tau = prev_sigma = None
    for k in order:
        s_k = sigma[k]
        if prev_tau is None:
            # from the first slice's centres to the grid face: half a slice at constant extinction
            tau = s_k * (0.5 * t)
        else:
            tau = _lateral_lookup(prev_tau, shift, exact) + 0.5 * t * (s_k + _lateral_lookup(prev_sigma, shift, exact))
        slices[k] = tau
        prev_tau, prev_sigma = tau, s_k
    tau = torch.stack(slices, 0)  # type: ignore[arg-type]
    inverse = [perm.index(a) for a in range(3)]
    return tau.permute(*inverse).contiguous()


def sun_transmittance(extinction: torch.Tensor, spec: GridSpec, sun_direction: torch.Tensor) -> torch.Tensor:
    """Transmittance exp(-tau) from each voxel towards the sun inside the cloud grid, (nx, ny, nz)."""
    return torch.exp(-optical_depth_towards(extinction, spec, sun_direction))
