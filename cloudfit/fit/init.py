"""Initial metaballs from the target image alone (never from a ground truth).

1. Distance transform of the cloud mask (``kornia.contrib.distance_transform`` of the sky mask: the
   distance, in pixels, from every cloud pixel to the nearest sky pixel).
2. Greedy disc packing: repeatedly take the not-yet-covered cloud pixel with the largest distance
   value ``D``, place a disc of radius ``D`` there and mark it covered; stop when 97 % of the cloud
   pixels are covered, when ``D`` falls below ``min_radius_px`` or at ``max_balls`` discs.
3. Unprojection with the camera: each disc centre pixel's ray is followed to the depth ``depth_km``
   (distance along the viewing axis: |look_at - position| for a render target's camera, the
   default photo distance otherwise); the ball radius is the disc radius times the pixel footprint
   at that depth, ``depth x 2 tan(fov / 2) / H``.
4. Density: from the target's alpha where known (an EXR render), the optical depth through the
   disc centre ``tau = -ln(1 - alpha)`` (capped at 12) gives ``d = 0.7 tau / (k R K)`` with extinction
   scale ``k``, radius ``R`` and ``K = integral f(s^2) ds = 0.999`` (0.7 allows for the overlap of
   neighbouring balls); without alpha ``tau = 6`` is assumed.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cloudfit.fit.params import ball_kernel_chord


def distance_transform(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (px) from every mask pixel to the nearest non-mask pixel (0 outside).
    Pixels beyond the image border count as non-mask, so a cloud cut by the border is not inflated
    beyond it."""
    from kornia.contrib import distance_transform as kdt

    padded = np.pad(mask.astype(np.float32), 1)
    bg = torch.from_numpy(1.0 - padded)[None, None]
    dt = kdt(bg, kernel_size=3, h=0.35)[0, 0].numpy()[1:-1, 1:-1].astype(np.float64)
    return np.where(mask, dt, 0.0)


def greedy_pack(mask: np.ndarray, dist: np.ndarray, max_balls: int, coverage: float, min_radius: float,
                covered: np.ndarray | None = None) -> list[tuple[tuple[int, ...], float]]:
    """Greedy packing of a mask (any number of dimensions) with discs / spheres: repeatedly the
    uncovered mask cell of largest ``dist`` (its distance to the outside, in cells) takes a ball of
    that radius, and every cell within it counts as covered; stop at ``coverage`` of the mask covered,
    at ``max_balls``, or when the largest distance left is below ``min_radius``. ``covered``: cells
    covered from the start. Returns [(cell index, radius in cells)]."""
    idx = np.indices(mask.shape).reshape(mask.ndim, -1).T.astype(np.float64)
    covered = np.zeros(mask.shape, dtype=bool) if covered is None else covered.copy()
    total = max(int(mask.sum()), 1)
    balls: list[tuple[tuple[int, ...], float]] = []
    while len(balls) < max_balls:
        cand = np.where(mask & ~covered, dist, 0.0)
        flat = int(np.argmax(cand))
        rad = float(cand.flat[flat])
        if rad < min_radius:
            break
        cell = tuple(int(i) for i in np.unravel_index(flat, mask.shape))
        covered |= (((idx - cell) ** 2).sum(1) <= rad * rad).reshape(mask.shape)
        balls.append((cell, rad))
        if (covered & mask).sum() >= coverage * total:
            break
    return balls


def pack_discs(mask: np.ndarray, max_balls: int = 24, coverage: float = 0.97, min_radius_px: float = 1.5,
               exclude: list[tuple[float, float, float]] | None = None) -> list[tuple[float, float, float]]:
    """Greedy disc packing of a mask (``greedy_pack`` on its distance transform): list of (x, y,
    radius) in pixels (x right, y down, centres); ``exclude``: discs (x, y, radius) already covered."""
    H, W = mask.shape
    yy, xx = np.mgrid[0:H, 0:W]
    covered = np.zeros_like(mask, dtype=bool)
    for x, y, r in exclude or []:
        covered |= (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= r * r
    packed = greedy_pack(mask, distance_transform(mask), max_balls, coverage, min_radius_px, covered)
    return [(x + 0.5, y + 0.5, rad) for (y, x), rad in packed]


def pixel_footprint(camera, depth_km: float) -> float:
    """Size (km) of one pixel at a distance ``depth_km`` along the viewing axis."""
    return depth_km * 2.0 * math.tan(math.radians(camera.fov_y_deg) / 2.0) / camera.height


def unproject(camera, x: float, y: float, depth_km: float) -> torch.Tensor:
    """World point (3,) at pixel (x, y) (continuous, top-left origin) and depth along the view axis."""
    right, up, forward = (v.double() for v in camera.basis())
    tan_half = math.tan(math.radians(camera.fov_y_deg) / 2.0)
    aspect = camera.width / camera.height
    sx = (x / camera.width * 2.0 - 1.0) * tan_half * aspect
    sy = (1.0 - y / camera.height * 2.0) * tan_half
    d = forward + sx * right + sy * up
    return camera.position.double() + depth_km * d


def balls_from_discs(discs, camera, depth_km: float, extinction: float, alpha: np.ndarray | None,
                     default_tau: float = 6.0):
    """(centres (B, 3), radii (B,), densities (B,)) float64 tensors for pixel discs."""
    foot = pixel_footprint(camera, depth_km)
    K = ball_kernel_chord()
    cs, rs, ds = [], [], []
    for x, y, r_px in discs:
        R = max(r_px, 0.5) * foot
        if alpha is not None:
            a = float(alpha[min(int(y), alpha.shape[0] - 1), min(int(x), alpha.shape[1] - 1)])
            tau = min(-math.log(max(1.0 - a, 1e-6)), 12.0)
            tau = max(tau, 0.5)
        else:
            tau = default_tau
        cs.append(unproject(camera, x, y, depth_km))
        rs.append(R)
        ds.append(0.7 * tau / (extinction * R * K))
    if not cs:
        z = torch.zeros(0, dtype=torch.float64)
        return torch.zeros(0, 3, dtype=torch.float64), z, z
    return torch.stack(cs), torch.tensor(rs, dtype=torch.float64), torch.tensor(ds, dtype=torch.float64)


def initial_balls(mask: np.ndarray, camera, depth_km: float, extinction: float, alpha: np.ndarray | None = None,
                  max_balls: int = 24, coverage: float = 0.97, min_radius_px: float = 1.5):
    """Initial metaballs from a cloud mask; returns (centres, radii, densities, discs)."""
    discs = pack_discs(mask, max_balls, coverage, min_radius_px)
    c, r, d = balls_from_discs(discs, camera, depth_km, extinction, alpha)
    return c, r, d, discs


def camera_depth(camera) -> float:
    """Distance (km) from the camera to its look-at point, the initial depth of the balls."""
    return float((camera.look_at.double() - camera.position.double()).norm())


def initial_sun_from_image(image: np.ndarray, mask: np.ndarray, camera) -> tuple[float, float]:
    """Heuristic sun (elevation, azimuth) in degrees for a photo: the sun is taken to be behind the
    camera's side that the cloud's brightness-weighted centroid leans to (bright side faces the sun),
    at 40 deg elevation."""
    from forward.colour import luminance

    lum = luminance(image)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return 40.0, 0.0
    w = lum[ys, xs]
    dx = float(((xs - xs.mean()) * w).sum() / max(w.sum(), 1e-12)) / max(mask.shape)
    right, up, forward = (v.double() for v in camera.basis())
    # towards the sun: mostly behind the camera, leaning right/left by the brightness asymmetry
    d = -0.6 * forward + 8.0 * dx * right
    d = d / d.norm()
    az = math.degrees(math.atan2(float(d[1]), float(d[0])))
    return 40.0, az
