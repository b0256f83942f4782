"""Physical priors of a fit and the noise scale that weighs them against the image.

A fit minimises ``|r|^2 + w |z|^2``: ``r`` the image residuals in loss units (``losses``), ``z`` the
priors' standardised residuals ``(q - mean) / sigma``. For the minimum to be the maximum of the
posterior ``p(image | params) p(params)`` the prior weight must be the variance of one residual,
counted the way the residuals are correlated: model error (and a path tracer's noise at a few
samples per pixel) is smooth over several pixels, so ``n`` correlated residuals carry less than ``n``
residuals' worth of information. ``block_noise_variance`` estimates that variance from sums over
blocks of ``b x b`` pixels (all channels and loss terms of a block summed): for independent residuals
``E[S_b^2] / n_b`` is their variance; for residuals equal within a block it is ``n_b`` times larger,
so a block counts once. The blocks are weighted (by cloud pixels at a stage's start, by the
Jacobian's weight at the optimum: the noise where the parameters look).

Priors (``FitOptions``; all switched off by ``priors = false``):

=================== ======================================== =========================================
quantity q          default prior                            why
=================== ======================================== =========================================
g                   N(0.85, 0.05)                            Mie mean cosine of water droplets in
                                                             visible light: 0.84-0.87
log10(1 - albedo)   N(-3.5, 0.75)                            water clouds in visible light: albedo
                                                             0.99-0.99999 at 2 sigma
log10 tau (photos)  none (option: N(1.3, 0.4), cumulus       one photo leaves tau nearly flat over a
                    tau 3-130 at 2 sigma)                    decade (2-13 on Cu-N091); measured, the
                                                             prior raised tau 10-25 % and cost 0.5-0.9
                                                             points of cloud RMSE, so it is off
exposure (photos)   N(initial estimate, 2 stops)             keeps a photo's unknown gain finite
gain (renders)      N(0, log2(1 + model_error)) stops        the forward model's brightness error
                                                             (absorbed here, not in g and density)
sun elevation       0.5-89.5 deg (a bound, not a Gaussian)   the sun lights the cloud from above the
                                                             horizon
=================== ======================================== =========================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Prior:
    """A Gaussian prior N(mean, sigma^2) on one scalar function of the state."""

    quantity: str  # "g", "log10_one_minus_albedo", "exposure_stops", "log10_ball_optical_thickness"
    mean: float
    sigma: float

    def value(self, state) -> torch.Tensor:
        if self.quantity == "g":
            return state.g
        if self.quantity == "log10_one_minus_albedo":
            return torch.log10(torch.clamp(1.0 - state.albedo, min=1e-12))
        if self.quantity == "exposure_stops":
            return state.exposure_stops
        if self.quantity == "log10_ball_optical_thickness":
            return log10_ball_optical_thickness(state)
        raise ValueError(f"unknown prior quantity {self.quantity!r}")

    def residual(self, state) -> torch.Tensor:
        return (self.value(state) - self.mean) / self.sigma

    def to_json(self) -> dict:
        return dict(quantity=self.quantity, mean=self.mean, sigma=self.sigma)


def log10_ball_optical_thickness(state) -> torch.Tensor:
    """log10 of the cloud's optical thickness as its balls state it: the area-weighted (radius^2)
    geometric mean of each ball's optical depth through its centre, extinction x density x radius x
    the kernel's chord (``params.ball_kernel_chord``). A smooth function of the state (the optical
    depth along the camera rays, reported by the uncertainties, also counts where balls overlap, so
    it is somewhat larger); safe at zero density (clamped at 1e-6)."""
    from cloudfit.fit.params import ball_kernel_chord

    tau = state.extinction_scale * state.densities * state.radii * ball_kernel_chord()
    w = state.radii.detach() ** 2
    return (w * torch.log10(torch.clamp(tau, min=1e-6))).sum() / torch.clamp(w.sum(), min=1e-30)


def build_priors(options, free, state, kind: str) -> list[Prior]:
    """The priors of the free groups (none when ``options.priors`` is off). The exposure prior is
    centred on ``state``'s exposure (the initial least-squares estimate) and only for photos."""
    if not options.priors:
        return []
    out = []
    if "g" in free:
        out.append(Prior("g", float(options.prior_g[0]), float(options.prior_g[1])))
    if "albedo" in free:
        out.append(Prior("log10_one_minus_albedo", float(options.prior_albedo[0]), float(options.prior_albedo[1])))
    if kind == "photo" and "densities" in free and options.prior_photo_optical_thickness[1] > 0:
        mean, sigma = options.prior_photo_optical_thickness
        out.append(Prior("log10_ball_optical_thickness", float(mean), float(sigma)))
    if "exposure" in free and kind == "photo" and options.prior_exposure_sigma > 0:
        out.append(Prior("exposure_stops", float(state.exposure_stops), float(options.prior_exposure_sigma)))
    elif "exposure" in free and kind != "photo" and options.model_error > 0:  # known exposure, model error
        out.append(Prior("exposure_stops", 0.0, float(math.log2(1.0 + options.model_error))))
    return out


def prior_residuals(priors: list[Prior], state) -> torch.Tensor:
    """Standardised prior residuals z (len(priors),)."""
    if not priors:
        return state.g.new_zeros(0)
    return torch.stack([p.residual(state).reshape(()) for p in priors])


def block_sums(residual_images: torch.Tensor, block: int) -> torch.Tensor:
    """Sums of residuals over b x b pixel blocks (partial blocks at the edges included).

    residual_images: (T, H, W, C) residuals of T loss terms -> (nH, nW) block sums over T, C and
    the block's pixels."""
    x = residual_images.sum(dim=(0, 3))  # (H, W)
    H, W = x.shape
    nH, nW = -(-H // block), -(-W // block)
    pad = x.new_zeros(nH * block, nW * block)
    pad[:H, :W] = x
    return pad.reshape(nH, block, nW, block).sum(dim=(1, 3))


def block_counts(weight: torch.Tensor, block: int, per_pixel: int) -> torch.Tensor:
    """Residual entries with nonzero weight per block: (nH, nW)."""
    return block_sums((weight > 0).to(torch.float64)[None, ..., None], block) * per_pixel


def block_noise_variance(residual_images: torch.Tensor, weight: torch.Tensor, block: int,
                         block_weights: torch.Tensor | None = None) -> dict:
    """Variance of one residual (loss units), counting residuals correlated within a block once.

    Args:
        residual_images: (T, H, W, C) image residuals (loss units) of T least-squares terms.
        weight: (H, W) pixel weights (0 = ignored pixel).
        block: block side in pixels.
        block_weights: (nH, nW) weights of the blocks (default: their counts of weighted entries).

    Returns dict(variance = sum_b w_b S_b^2 / n_b / sum_b w_b (at least the independent-residual
    estimate), iid_variance, inflation = variance / iid_variance, blocks = blocks used)."""
    r = residual_images.detach().to(torch.float64)
    T, H, W, C = r.shape
    S = block_sums(r, block)
    n = block_counts(weight.detach().to(torch.float64), block, T * C)
    sq = block_sums(r * r, block)
    w = n if block_weights is None else block_weights.detach().to(torch.float64)
    use = (n > 0) & (w > 0)
    if not bool(use.any()):
        return dict(variance=0.0, iid_variance=0.0, inflation=1.0, blocks=0)
    wu, nu = w[use], n[use]
    corr = float((wu * S[use] ** 2 / nu).sum() / wu.sum())
    iid = float((wu * sq[use] / nu).sum() / wu.sum())
    var = max(corr, iid)
    return dict(variance=var, iid_variance=iid, inflation=var / iid if iid > 0 else 1.0, blocks=int(use.sum()))


def level_block(block_px: int, level: int) -> int:
    """The block side at pyramid level ``level`` (same physical area as ``block_px`` at full size)."""
    return max(1, int(round(block_px / 2 ** level)))


def stage_prior_weight(objective, u: torch.Tensor, block_px: int) -> dict:
    """The prior weight of a stage: the block noise variance of the image residuals at u (at the
    stage's start), blocks weighted by their cloud pixels. Several views (``views``): the mean of
    the views' variances (each view's residuals are normalised by its own target)."""
    from cloudfit.fit.views import objective_views

    ests = []
    for view in objective_views(objective):
        with torch.no_grad():
            imgs = view.residual_images(u)
        data = view.data
        b = level_block(block_px, data.level)
        cloud_w = block_sums(data.cloud.to(torch.float64)[None, ..., None], b)
        ests.append(block_noise_variance(imgs, data.weight, b, cloud_w if bool((cloud_w > 0).any()) else None))
    if len(ests) == 1:
        return ests[0]
    var = float(np.mean([e["variance"] for e in ests]))
    iid = float(np.mean([e["iid_variance"] for e in ests]))
    return dict(variance=var, iid_variance=iid, inflation=var / iid if iid > 0 else 1.0,
                blocks=int(sum(e["blocks"] for e in ests)), views=len(ests))
