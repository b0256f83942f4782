"""Automatic cloud / sky / ignore masks of a photo.

A cumulus photo has three kinds of pixels: sky (smooth in colour and brightness across the frame:
blue overhead, paler and whiter towards the horizon), cloud (brighter than the sky behind it, or
grey next to bright cloud: the shaded base) and everything else (ground, trees, buildings:
connected to the bottom of the frame, darker than the sky or warm/green in colour), which the fit
ignores. The mask is built from these cues:

1. **Sky seeds**: the normalised blue-red ratio ``(b - r) / (b + r)`` above an Otsu threshold, and
   not darker than half the seeds' median (a dark ground can be bluish).
2. **A smooth sky model**: log-luminance and blue-red ratio as quadratic polynomials of the pixel
   position, fitted to the sky pixels and refitted as pixels that the model explains join the sky
   (three rounds), so a paler, dimmer sky low in the frame is sky, not cloud.
3. **Ground**: connected regions touching the bottom edge that are darker than the sky model
   (below ``ground_dark`` of it), and warm/green regions of any brightness (ploughed fields,
   grass) covering at least ``ground_width`` of the bottom row (a cloud lit orange by a low sun
   does not, nor do warm cloud bases above a dark horizon); sky-like pixels excluded; ignored.
4. **Cloud**: cores brighter than the sky model by ``core_contrast``, plus pixels the sky model does
   not explain within ``base_reach`` (a fraction of the frame's short edge) of a core (the grey,
   shaded parts); small specks removed, holes filled; any number of clouds.

With too few sky seeds (a sunset sky that is nowhere blue) the sky model is taken from the frame's
top rows if they are smooth; if they are not (an overcast or all-cloud frame) there is no sky and
``check_photo_content`` refuses the frame in one line, asking for ``--mask``.
"""

from __future__ import annotations

import numpy as np

from forward.colour import luminance

__all__ = ["clean_mask", "photo_masks"]


def _design(h: int, w: int, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Quadratic polynomial features of pixel positions (normalised to [-1, 1])."""
    y = 2.0 * ys / max(h - 1, 1) - 1.0
    x = 2.0 * xs / max(w - 1, 1) - 1.0
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)


def _fit_field(values: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Least-squares quadratic surface through ``values[sel]``, evaluated on the whole frame."""
    h, w = values.shape
    ys, xs = np.nonzero(sel)
    A = _design(h, w, ys.astype(float), xs.astype(float))
    coef, *_ = np.linalg.lstsq(A, values[ys, xs], rcond=None)
    gy, gx = np.mgrid[0:h, 0:w]
    return (_design(h, w, gy.ravel().astype(float), gx.ravel().astype(float)) @ coef).reshape(h, w)


def clean_mask(mask: np.ndarray, min_fraction: float = 1e-3) -> np.ndarray:
    """``mask`` without connected blobs smaller than ``min_fraction`` of the image (at least 4 px),
    holes filled (the project's one mask cleaner: photos, renders, multi-view targets)."""
    from scipy import ndimage

    min_size = max(4, int(min_fraction * mask.size))
    lab, n = ndimage.label(mask)
    if n:
        sizes = ndimage.sum(mask, lab, range(1, n + 1))
        keep = np.zeros(n + 1, bool)
        keep[1:] = sizes >= min_size
        mask = keep[lab]
    return ndimage.binary_fill_holes(mask)


def photo_masks(img: np.ndarray, *, core_contrast: float = 0.3, base_reach: float = 0.04,
                ground_dark: float = 0.6, ground_width: float = 0.5, sky_tolerance: tuple[float, float] = (0.18, 0.07)
                ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(cloud, ignore, info) for a linear photo (H, W, 3); see the module docstring.

    Args:
        img: (H, W, 3) linear RGB, any scale.
        core_contrast: a cloud core is brighter than the sky model by this fraction.
        base_reach: unexplained pixels within this fraction of the short edge of a core are cloud.
        ground_dark: a bottom-connected region darker than this fraction of the sky model is ground.
        ground_width: a warm/green region covering this fraction of the bottom row is ground.
        sky_tolerance: (log-luminance, blue-red ratio) a pixel may differ from the sky model and be sky.
    Returns:
        cloud (H, W) bool, ignore (H, W) bool, info dict (method, thresholds, fractions).
    """
    from scipy import ndimage
    from skimage.filters import threshold_otsu

    h, w = img.shape[:2]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    nbr = (b - r) / np.maximum(b + r, 1e-6)
    lum = luminance(img)
    lum = np.maximum(lum, 1e-6 * max(float(lum.max()), 1e-12))  # log-safe at black pixels
    loglum = np.log(lum)
    try:
        thr = float(threshold_otsu(nbr))
    except ValueError:
        thr = 0.2
    thr = float(np.clip(thr, 0.05, 0.45))
    seeds = nbr > thr
    if seeds.any():  # dark pixels (ground in shadow, noise) are not sky however blue their ratio
        seeds &= loglum > np.median(loglum[seeds]) + np.log(0.5)
    seeded_from = "blue-red ratio (Otsu)"
    if seeds.mean() < 0.03:  # nowhere blue: overcast or sunset; the top rows are the sky's best guess
        seeds = np.zeros_like(seeds)
        seeds[: max(2, h // 10)] = True
        seeded_from = "top rows (too few blue pixels)"
    tol_l, tol_c = sky_tolerance
    if seeded_from.startswith("top rows"):
        rough = float(np.std(loglum[seeds] - _fit_field(loglum, seeds)[seeds]))
        if rough > 0.5 * tol_l:  # the top rows are not a smooth sky either (grey texture, all cloud):
            cloud = clean_mask(np.ones((h, w), bool))  # no sky to model; check_photo_content asks for --mask
            info = dict(method="no sky found (no blue pixels, top rows not smooth)", threshold=thr,
                        seeds=seeded_from, top_rows_roughness=rough, sky_fraction=0.0,
                        cloud_fraction=1.0, ignore_fraction=0.0)
            return cloud, np.zeros((h, w), bool), info
    sky = seeds.copy()
    ground = np.zeros_like(sky)
    for _ in range(3):
        m_l, m_c = _fit_field(loglum, sky), _fit_field(nbr, sky)
        explained = (np.abs(loglum - m_l) < tol_l) & (np.abs(nbr - m_c) < tol_c)
        # ground: regions darker than the sky there, connected to the bottom edge; and warm / green
        # regions (fields, grass: any brightness) standing on the bottom edge across much of its width
        # (a cloud lit orange by a low sun does not, nor do warm cloud bases above a dark horizon)
        unexplained = ~explained & ~seeds
        dark = unexplained & (loglum < m_l + np.log(ground_dark))
        lab, _ = ndimage.label(dark)
        bottom = np.unique(lab[-1])
        ground = np.isin(lab, bottom[bottom > 0])
        warm = unexplained & ~dark & (r > 1.15 * b) & (g > 1.02 * b)
        lab, n = ndimage.label(warm)
        if n:
            width = np.bincount(lab[-1], minlength=n + 1)
            wide = np.nonzero(width[1:] >= ground_width * w)[0] + 1
            ground |= np.isin(lab, wide)
        sky = (seeds | explained) & ~ground
    core = (loglum > m_l + np.log(1.0 + core_contrast)) & ~ground
    core = clean_mask(core, 2e-4)
    reach = max(1, int(round(base_reach * min(h, w))))
    near = ndimage.binary_dilation(core, iterations=reach)
    cloud = clean_mask(core | (~sky & ~ground & near))
    cloud &= ~ground
    info = dict(method="smooth sky model (quadratic in position) + brightness cores + bottom-connected ground",
                threshold=thr, seeds=seeded_from, sky_luminance=float(np.exp(np.median(loglum[sky]))) if sky.any() else 0.0,
                sky_fraction=float(sky.mean()), cloud_fraction=float(cloud.mean()),
                ignore_fraction=float(ground.mean()))
    return cloud, ground, info
