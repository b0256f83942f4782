"""``multiple_scattering = "auto"``: the cheapest method whose estimated error meets a tolerance.

"Model no more than the scene needs." ``render.tolerance`` (default 0.05) is a target for the
relative RMSE per cloud pixel of the rendered image. ``choose_settings`` estimates the candidates'
errors a posteriori, from three cheap solves of the scene itself, and returns the cheapest candidate
that meets the tolerance, with a report of what it estimated and why it chose.

Candidates, cheapest first (the measured cost order, docs/multiple-scattering.md):

    none (single scattering) < diffusion < discrete_ordinates n = 2, 4, 6, 8

(The paper's ``reference_pattern`` is not a candidate, to keep the ladder short: it costs more than
the diffusion and the ordinates at n = 2, and is 85 % too dark on the cumulus; on thin slabs (tau 0.5)
it can beat the diffusion (docs/data/ms_failure_maps.csv), a regime the ordinates cover. It stays
selectable by name.)

The estimate. Render the scene (through a camera of at most ``PREVIEW_PIXELS`` on the long edge) with
the discrete ordinates at n = 2 on the scene's multiple-scattering grid (spacing h, image B), at
n = 2 on a grid twice as coarse (2h, image A) and at n = 4 on the scene's grid (image C). Assuming
errors ~ 1/n in angle and ~ h in space (first-order upwind sweeps),

    spatial error at h        e_s = 2 |B - A|   (SPATIAL_SAFETY, a margin: ~ h gives |B - A|, measured slower)
    angular error at n        e_a(n) = (4 / n) |C - B|
    converged image           L = C + (C - B) + (B - A) = 2 C - A
    ordinates' error          e(n) = sqrt(e_a(n)^2 + e_s^2)
    none / diffusion          e(M) = |I_M - L|

where |X| = sqrt(mean over cloud pixels X^2) / mean(L) (all colours; cloud: alpha > 0.5). For
n >= 6 the error is predicted, not rendered. Measured against Mitsuba on the cumulus (sun; sun + sky;
docs/multiple-scattering.md) the estimate ranks the candidates right and, since the TMS first order,
was 1.7-3.1x the measured error of the ordinates with e_s = |B - A| (conservative: they converge
faster than 1/n there; a 1/n^2 law fits the cumulus but is below the ordinates' own error on most
single slab views, so it was not adopted). On 28 views of smaller 3-D clouds (the Mitsuba acceptance
and three-view targets, experiments/auto_calibration.py) e_s = |B - A| was below the measured error
on 15 of 58 ordinates cases, hence the margin 2 on the ordinates' spatial term (``SPATIAL_SAFETY``;
L and so the none / diffusion estimates keep |B - A|).
``auto`` takes the first candidate in cost order with e <= tolerance; when none does, the cheapest
candidate within a quarter of the tolerance of the best estimate (where the grid's own error
dominates, more directions buy nearly nothing), reported as not meeting it (and, when the spatial
error alone is above the tolerance, the report says to lower ``render.ms_downsample``).

What the estimate does not see (the report's ``not_estimated``): the ray march's step, the first
order (exact at any voxel optical depth, forward/first_order.py), and departures from the assumed
convergence rates: where the ordinates are far from converged in space (optically thick coarse cells)
the estimate is a symptom, not a measurement.

The choice is discrete and made without gradients; the image and its gradients are the chosen
method's. Fits that render many times should choose once (``choose_settings``) and pin the result.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from forward.render import RenderResult

PREVIEW_PIXELS = 128
#: a safety margin on the ordinates' spatial error term: e_s = SPATIAL_SAFETY x |B - A|, where error ~ h
#: would make it 1 (the extrapolated image L = 2C - A and so the none / diffusion estimates keep the
#: factor 1: this is a margin on the ordinates' estimate, not another convergence law). On 28 views of
#: 3-D clouds against Mitsuba (experiments/auto_calibration.py: the acceptance set and the three-view
#: targets, 40-voxel grids: 20 coarse cells) |B - A| alone was below the measured model error on 15 of 58
#: resolved ordinates cases (down to 0.53x), all where |B - A| was 4.8-12 %: such grids are not yet in
#: the range where the error is ~ h (one of those clouds lost 7.5 and then 7.7 points from
#: ms_downsample 4 to 2 to 1, where ~ h would lose 7.5 and 3.8). With 2, 1 of the 58 was below (0.95x)
#: and the median estimate was 1.85-2.4x the measured error.
SPATIAL_SAFETY = 2.0
UNMET_MARGIN = 0.25  # when no candidate meets the tolerance: the cheapest within this x tolerance of the best
ORDINATES_LADDER = (2, 4, 6, 8)
# a candidate: (label, multiple_scattering, ordinates_n)
Candidate = tuple[str, str, int]


def candidates() -> list[Candidate]:
    """The candidates in cost order (cheapest first)."""
    out: list[Candidate] = [("none", "none", 2), ("diffusion", "diffusion", 2)]
    out += [(f"discrete_ordinates n={n}", "discrete_ordinates", n) for n in ORDINATES_LADDER]
    return out


def preview_camera(camera, pixels: int = PREVIEW_PIXELS):
    """The same camera with at most ``pixels`` on the long edge (aspect ratio kept)."""
    scale = min(1.0, pixels / max(camera.width, camera.height))
    if scale >= 1.0:
        return camera
    return dataclasses.replace(camera, width=max(2, round(camera.width * scale)),
                               height=max(2, round(camera.height * scale)))


def cloud_pixels(alpha: torch.Tensor) -> torch.Tensor:
    """The pixels (H, W) bool where the cloud is: alpha > 0.5, or above half the largest alpha for a
    cloud that is nowhere that opaque (a thin cloud is judged where it is seen at all)."""
    top = float(alpha.max()) if alpha.numel() else 0.0
    return alpha > 0.5 * min(1.0, top) if top > 0.0 else torch.zeros_like(alpha, dtype=torch.bool)


def relative_norm(difference: torch.Tensor, cloud: torch.Tensor, mean_reference: float) -> float:
    """sqrt(mean over the ``cloud`` pixels (H, W) of difference^2) / mean_reference for an (H, W, 3)
    image difference; 0 when the mask is empty or the reference is black."""
    if not bool(cloud.any()) or not mean_reference > 0.0:
        return 0.0
    return float((difference[cloud] ** 2).mean().sqrt()) / mean_reference


def _requires_grad(*objects) -> bool:
    """Whether any tensor field of these dataclass-like objects requires a gradient."""
    for obj in objects:
        for value in vars(obj).values() if hasattr(obj, "__dict__") else ():
            if isinstance(value, torch.Tensor) and value.requires_grad:
                return True
    return False


def choose_settings(density, medium, sun, sky, camera, settings, ray_hull=None):
    """Resolve ``multiple_scattering = "auto"`` for this scene.

    Args: as ``forward.render.render``; ``settings.tolerance`` is the target.

    Returns:
        (settings with the chosen ``multiple_scattering`` and ``ordinates_n``, report, result) where
        the report holds ``chosen`` (a label), ``method`` and ``ordinates_n`` (the settings it
        stands for), ``tolerance``, ``met`` (bool), ``estimated_error`` and
        ``estimated_bias`` per candidate evaluated, ``spatial_error`` (None with ``spatial_estimated``
        False: the twice-coarser grid out of its asymptotic range), ``preview``, ``seconds``,
        ``why`` and ``not_estimated``; ``result`` is the chosen candidate's ``RenderResult`` when the
        preview was the full image and no input needs a gradient (so it need not be rendered again),
        else None.
    """
    from forward.render import render

    t0 = time.perf_counter()
    tol = float(settings.tolerance)
    cam = preview_camera(camera)
    full_size = cam is camera
    reuse = full_size and not (torch.is_grad_enabled() and _requires_grad(density, medium, sun, sky, camera))
    hull = ray_hull if full_size else None
    d = int(settings.ms_downsample)
    results: dict[str, RenderResult] = {}
    seconds: dict[str, float] = {}

    def preview(label: str, method: str, n: int, factor: int = d) -> torch.Tensor:
        st = dataclasses.replace(settings, multiple_scattering=method, ordinates_n=n, ms_downsample=factor)
        t = time.perf_counter()
        with torch.no_grad():
            res = render(density, medium, sun, sky, cam, st, hull)
        seconds[label] = round(time.perf_counter() - t, 3)
        results[label] = res
        return res.radiance.detach().to(torch.float64)

    img_a = preview(f"discrete_ordinates n=2 (ms_downsample {2 * d})", "discrete_ordinates", 2, 2 * d)
    img_b = preview("discrete_ordinates n=2", "discrete_ordinates", 2)
    img_c = preview("discrete_ordinates n=4", "discrete_ordinates", 4)
    cloud = cloud_pixels(results["discrete_ordinates n=4"].alpha.detach())
    limit = 2 * img_c - img_a  # the converged image: C + (C - B) + (B - A)
    mean_c = float(img_c[cloud].mean()) if bool(cloud.any()) else 0.0
    mean_ref = float(limit[cloud].mean()) if bool(cloud.any()) else 0.0
    # the twice-coarser grid must be in the range where the error is ~ h: where the extrapolation
    # takes away more than half of the light (optically very thick coarse cells: a tau-50 slab on 4
    # coarse cells extrapolated to 3 % of C and auto chose single scattering, -100 % in transmission)
    # the spatial error cannot be estimated; then C stands for the converged image, the errors are
    # the angular part alone (lower bounds) and the tolerance is never reported as met. One-sided on
    # purpose: a two-sided test (|L - C| > C / 2) was tried and made tau-2 slab transmission (T60,
    # where the extrapolation brightens) take the diffusion, -36 % against the MC, instead of n = 8, -16 %
    spatial_estimated = mean_ref >= 0.5 * mean_c
    if not spatial_estimated:
        limit, mean_ref = img_c, mean_c
    spatial = SPATIAL_SAFETY * relative_norm(img_b - img_a, cloud, mean_ref) if spatial_estimated else 0.0
    angular4 = relative_norm(img_c - img_b, cloud, mean_ref)
    errors: dict[str, float] = {}
    biases: dict[str, float] = {}
    chosen: Candidate | None = None
    for cand in candidates():
        label, method, n = cand
        if method == "discrete_ordinates":
            err = math.hypot(angular4 * 4.0 / n, spatial)
            if label in results:
                img = results[label].radiance.detach().to(torch.float64)
                biases[label] = round(float(img[cloud].mean()) / mean_ref - 1.0, 5) if mean_ref > 0 else 0.0
        else:
            img = preview(label, method, n)
            err = relative_norm(img - limit, cloud, mean_ref)
            biases[label] = round(float(img[cloud].mean()) / mean_ref - 1.0, 5) if mean_ref > 0 else 0.0
        errors[label] = round(err, 5)
        if err <= tol and spatial_estimated:
            chosen = cand
            break
    met = chosen is not None
    if chosen is None:
        # nothing meets the tolerance: more angular resolution buys less than a quarter of the
        # tolerance beyond the cheapest candidate within that margin of the best (where the grid's
        # own error dominates, n = 8 costs ~4x n = 4 for almost nothing)
        best = min(errors.values())
        chosen = next(c for c in candidates() if c[0] in errors and errors[c[0]] <= best + UNMET_MARGIN * tol)
    label, method, n = chosen
    if met:
        why = f"{label}: the cheapest candidate whose estimated error {errors[label]:.3f} <= tolerance {tol:g}"
    else:
        why = (f"no candidate meets tolerance {tol:g} (the best estimate is {min(errors.values()):.3f}); using {label}, the "
               f"cheapest within {UNMET_MARGIN:g} x the tolerance of it ({errors[label]:.3f})")
        if not spatial_estimated:
            why += ("; the multiple-scattering grid's own error could not be estimated (on a grid twice as coarse the "
                    "solve is out of its asymptotic range: the cells are optically too thick), so these are the angular "
                    f"errors alone and whether the tolerance is met is unknown: lower render.ms_downsample (now {d})")
        elif spatial > tol:
            why += (f"; the multiple-scattering grid's own error is estimated at {spatial:.3f}: lower render.ms_downsample "
                    f"(now {d}) for a finer grid")
    report = {
        "chosen": label, "method": method, "ordinates_n": n, "tolerance": tol, "met": met, "why": why,
        "estimated_error": errors, "estimated_bias": biases,
        "spatial_error": round(spatial, 5) if spatial_estimated else None, "spatial_estimated": spatial_estimated,
        "angular_error_n4": round(angular4, 5),
        "preview": {"width": cam.width, "height": cam.height, "cloud_pixels": int(cloud.sum())},
        "preview_seconds": seconds,
        "seconds": round(time.perf_counter() - t0, 3),
        "not_estimated": "the ray-march step; departures from errors ~ 1/n in angle and ~ h in space",
    }
    resolved = dataclasses.replace(settings, multiple_scattering=method, ordinates_n=n)
    return resolved, report, (results.get(label) if reuse else None)
