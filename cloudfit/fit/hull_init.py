"""Initial metaballs for several views of one cloud: a sphere packing of the views' visual hull.

The single-view start (``cloudfit.fit.init``) packs discs into view 0's cloud mask and unprojects
them to one depth: a flat sheet of balls facing view 0, which every other view sees edge-on. With
two or more views whose cameras are known, the cloud's 3-D outline is known too, up to the concave
parts no view sees: the *visual hull*, the voxels that every view seeing them sees on a cloud pixel
(``voxels.cloud_hull``). This module starts the fit from balls packed into that hull:

1. Box: a cube around the single-view start's balls (the cloud's outline seen from view 0, placed at
   its depth), ``box_scale`` times their largest extent on a side (the cloud's depth along view 0 is
   not known from view 0; the other views bound it), ``resolution`` cubic voxels on a side.
2. Hull: ``voxels.cloud_hull`` of every view's cloud mask dilated by ``dilate_px`` pixels (a mask
   one pixel too tight in one view would cut the hull everywhere behind it); only connected parts
   of at least ``min_component_voxels`` voxels are kept (single voxels left between the views'
   cones are not cloud).
3. Greedy sphere packing of the hull's Euclidean distance transform (``scipy.ndimage``), as the
   disc packing does in 2-D: the uncovered hull voxel deepest inside the hull takes a ball whose
   support radius is its distance to the hull's outside; stop at ``coverage`` of the hull's voxels
   covered, at ``max_balls`` balls, or below ``min_radius_voxels``.
4. Densities: one for all balls, set so that the balls' density integrated over the volume equals the
   single-view start's. That start's densities come from view 0's alpha (``init.balls_from_discs``)
   and were tuned with the fit's thickness starts (``init_thickness_starts``); keeping its amount of
   cloud makes the two starts differ in shape only.

Measured on the tomography targets: docs/fitting.md ("A start from the views' visual hull, and where
the 3-D error sits").
"""

from __future__ import annotations

import math

import numpy as np
import torch

from forward.grid import GridSpec


def hull_box(centres: torch.Tensor, radii: torch.Tensor, resolution: int, box_scale: float = 1.6) -> GridSpec:
    """Cube (km) around the balls' support, ``box_scale`` x their largest extent on a side, split into
    ``resolution``^3 voxels."""
    from forward.metaballs import metaball_bounds

    lo, hi = metaball_bounds(centres, radii)
    side = box_scale * max(h - l for l, h in zip(lo, hi, strict=True))
    mid = [(a + b) / 2.0 for a, b in zip(lo, hi, strict=True)]
    lower = tuple(m - side / 2.0 for m in mid)
    upper = tuple(m + side / 2.0 for m in mid)
    n = int(resolution)
    return GridSpec(lower, upper, (n, n, n))  # type: ignore[arg-type]


def visual_hull(spec: GridSpec, cameras: list, clouds: list, dilate_px: int = 1,
                min_component_voxels: int = 8) -> np.ndarray:
    """(nx, ny, nz) bool: the visual hull of the views' cloud masks (each (H, W) bool, dilated by
    ``dilate_px``), its connected parts smaller than ``min_component_voxels`` removed."""
    from scipy import ndimage

    from cloudfit.fit.voxels import cloud_hull

    masks = [ndimage.binary_dilation(np.asarray(c, bool), iterations=int(dilate_px)) if dilate_px > 0
             else np.asarray(c, bool) for c in clouds]
    hull = cloud_hull(spec, cameras, masks).numpy()
    labels, n = ndimage.label(hull)
    if n == 0:
        return hull
    sizes = ndimage.sum(hull, labels, index=np.arange(1, n + 1))
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = sizes >= min_component_voxels
    return keep[labels]


def pack_spheres(hull: np.ndarray, max_balls: int = 24, coverage: float = 0.97,
                 min_radius_voxels: float = 1.5) -> list[tuple[int, int, int, float]]:
    """Greedy sphere packing of a voxel mask (``init.greedy_pack`` on its Euclidean distance
    transform): list of (i, j, k, radius in voxels), the deepest uncovered voxel first, radius = its
    distance to the mask's outside (voxels beyond the box count as outside)."""
    from scipy import ndimage

    from cloudfit.fit.init import greedy_pack

    dist = ndimage.distance_transform_edt(np.pad(hull, 1))[1:-1, 1:-1, 1:-1]
    return [(i, j, k, rad) for (i, j, k), rad in greedy_pack(hull, dist, max_balls, coverage, min_radius_voxels)]


def integrated_density(centres: torch.Tensor, radii: torch.Tensor, densities: torch.Tensor,
                       resolution: int = 64) -> float:
    """The balls' density integrated over the volume (km^3), on cubic voxels of their own grid."""
    from forward.metaballs import grid_spec_for_metaballs, voxelize_metaballs

    spec = grid_spec_for_metaballs(centres, radii, resolution, 1.0)
    with torch.no_grad():
        v = voxelize_metaballs(centres, radii, densities, spec)
    return float(v.sum()) * math.prod(spec.spacing)


def hull_balls(cameras: list, clouds: list, start: tuple, *, resolution: int = 48, box_scale: float = 1.6,
               dilate_px: int = 1, max_balls: int = 24, coverage: float = 0.97, min_radius_voxels: float = 1.5):
    """Balls packed into the views' visual hull.

    cameras: one ``PinholeCamera`` per view; clouds: one (H, W) bool cloud mask per view (the same
    order); start: (centres (B, 3) km, radii (B,) km, densities (B,)), the single-view start of view 0
    (its box and its amount of cloud are used). Returns (centres (M, 3), radii (M,), densities (M,))
    float64 tensors and an info dict; M = 0 (and info["reason"]) when the hull is empty.
    """
    c0, r0, d0 = (torch.as_tensor(x, dtype=torch.float64) for x in start)
    info: dict = dict(method="visual hull", views=len(cameras), resolution=int(resolution))
    if c0.shape[0] == 0:
        info["reason"] = "the single-view start has no ball"
        return c0, r0, d0, info
    spec = hull_box(c0, r0, resolution, box_scale)
    hull = visual_hull(spec, cameras, clouds, dilate_px)
    info["hull_voxels"] = int(hull.sum())
    packed = pack_spheres(hull, max_balls, coverage, min_radius_voxels)
    if not packed:
        info["reason"] = f"no sphere of {min_radius_voxels} voxels fits the visual hull ({int(hull.sum())} voxels)"
        z = torch.zeros(0, dtype=torch.float64)
        return torch.zeros(0, 3, dtype=torch.float64), z, z, info
    h = spec.spacing[0]
    lower = torch.tensor(spec.lower, dtype=torch.float64)
    centres = torch.stack([lower + (torch.tensor([i, j, k], dtype=torch.float64) + 0.5) * h for i, j, k, _ in packed])
    radii = torch.tensor([(rad + 0.5) * h for *_, rad in packed], dtype=torch.float64)
    unit = integrated_density(centres, radii, torch.ones_like(radii))
    amount = integrated_density(c0, r0, d0)
    densities = torch.full_like(radii, amount / max(unit, 1e-30))
    info.update(balls=len(packed), voxel_km=h)
    return centres, radii, densities, info
