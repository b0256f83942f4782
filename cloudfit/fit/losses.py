"""Losses, image pyramids and the fit objective (render a parameter vector, compare with the target).

Loss terms (weights from ``FitOptions.loss``), with ``w`` the per-pixel weight (0 on ignored pixels,
optionally restricted to the dilated cloud mask), ``f`` the fitted and ``t`` the target image:

* ``l2``      sum w (f - t)^2 / sum w t^2                      (relative MSE; sqrt = relative RMSE)
* ``log_l2``  sum w (ln(f + e) - ln(t + e))^2 / (3 sum w),   e = ``log_eps`` x mean(t)
* ``l1``      sum w |f - t| / sum w |t|
* ``log_l1``  sum w |ln(f + e) - ln(t + e)| / (3 sum w)
* ``ssim``    1 - weighted mean of the SSIM map (kornia.metrics.ssim, 7 px window, images divided
              by the target's maximum)
* ``ms_ssim`` 1 - MS-SSIM (kornia.losses.MS_SSIMLoss with alpha = 1, i.e. without its L1 part)

``l2`` and ``log_l2`` are sums of squares, so they are also served as a residual vector to the
least-squares solvers (Levenberg-Marquardt, Dogleg, Gauss-Newton); the others only to the
minimisers (Adam, L-BFGS, BFGS). Regulariser (stated): ``reg_weight`` x ||u - u_stage_start||^2 on the
unconstrained vector (a weak ridge, default 1e-9, that keeps J^T J invertible for parameters the
image does not constrain, e.g. a ball hidden behind another), appended as residuals.

Coarse-to-fine: the target is reduced with ``kornia.geometry.transform.build_pyramid`` (Gaussian
pyrdown); at pyramid level l the scene is rendered directly at the level's size (2^l times fewer
pixels per axis) with a voxel grid 2^l times coarser, so coarse levels are cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

LOSS_TERMS = ("l2", "log_l2", "l1", "log_l1", "ssim", "ms_ssim")
LSQ_TERMS = ("l2", "log_l2")


def image_pyramid(img: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """[(H, W, C), (H/2, W/2, C), ...] with ``levels`` + 1 entries (kornia build_pyramid)."""
    from kornia.geometry.transform import build_pyramid

    x = img.permute(2, 0, 1)[None]
    pyr = build_pyramid(x, levels + 1) if levels > 0 else [x]
    return [p[0].permute(1, 2, 0).contiguous() for p in pyr]


def weight_pyramid(w: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """Pixel weights per level: a pixel keeps weight only if all of it was weighted (min-pooling)."""
    out = [w]
    for _ in range(levels):
        x = out[-1]
        H, W = x.shape
        x = x[: H // 2 * 2, : W // 2 * 2].reshape(H // 2, 2, W // 2, 2).amin(dim=(1, 3))
        out.append(x)
    return out


def fit_pyramid_shapes(shapes: list[tuple[int, int]], pyr: list[torch.Tensor]) -> list[torch.Tensor]:
    # no caller pins the two lengths: levels past the shorter list are dropped, as before
    return [p[:h, :w] for p, (h, w) in zip(pyr, shapes, strict=False)]


@dataclass
class LevelData:
    """Target image, weights and cloud mask at one pyramid level (torch, model dtype)."""

    image: torch.Tensor  # (H, W, 3)
    weight: torch.Tensor  # (H, W)
    cloud: torch.Tensor  # (H, W) bool
    level: int

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


def build_levels(image: np.ndarray, weight: np.ndarray, cloud: np.ndarray, levels: int, dtype,
                 loss_mask: str = "all") -> list[LevelData]:
    """Per-level target data (level 0 = full size)."""
    from scipy import ndimage

    img = torch.as_tensor(image, dtype=dtype)
    w = torch.as_tensor(weight, dtype=dtype)
    if loss_mask == "cloud":
        w = w * torch.as_tensor(cloud, dtype=dtype)
    elif loss_mask == "dilated":
        r = max(2, int(0.05 * max(cloud.shape)))
        w = w * torch.as_tensor(ndimage.binary_dilation(cloud, iterations=r), dtype=dtype)
    imgs = image_pyramid(img, levels)
    ws = weight_pyramid(w, levels)
    cl = weight_pyramid(torch.as_tensor(cloud, dtype=dtype), levels)
    out = []
    for lv in range(levels + 1):
        h, wd = min(imgs[lv].shape[0], ws[lv].shape[0]), min(imgs[lv].shape[1], ws[lv].shape[1])
        out.append(LevelData(imgs[lv][:h, :wd], ws[lv][:h, :wd], cl[lv][:h, :wd] > 0, lv))
    return out


class LossFunction:
    """Weighted losses of a fitted image against one level's target."""

    def __init__(self, terms: dict[str, float], data: LevelData, log_eps: float = 0.02):
        bad = [k for k in terms if k not in LOSS_TERMS]
        if bad:
            raise ValueError(f"unknown loss term(s) {bad}; known: {', '.join(LOSS_TERMS)}")
        self.terms = {k: float(v) for k, v in terms.items() if float(v) != 0.0}
        self.data = data
        t, w = data.image, data.weight
        self.wsum = w.sum().clamp_min(1e-12)
        self.norm_l2 = (w[..., None] * t * t).sum().clamp_min(1e-30)
        self.norm_l1 = (w[..., None] * t.abs()).sum().clamp_min(1e-30)
        self.eps = log_eps * float(t.mean().clamp_min(1e-12))
        self.log_t = torch.log(t + self.eps)
        self._msssim: torch.nn.Module | None = None

    @property
    def least_squares(self) -> bool:
        return all(k in LSQ_TERMS for k in self.terms)

    def residual_images(self, f: torch.Tensor) -> torch.Tensor:
        """(T, H, W, C) residuals of the T least-squares terms (T = 0 without any)."""
        t, w = self.data.image, self.data.weight[..., None]
        parts = []
        if "l2" in self.terms:
            parts.append(torch.sqrt(self.terms["l2"] * w / self.norm_l2) * (f - t))
        if "log_l2" in self.terms:
            parts.append(torch.sqrt(self.terms["log_l2"] * w / (3.0 * self.wsum)) *
                         (torch.log(f.clamp_min(0.0) + self.eps) - self.log_t))
        if not parts:
            return f.new_zeros((0,) + tuple(f.shape))
        return torch.stack(parts)

    def residuals(self, f: torch.Tensor) -> torch.Tensor:
        """Residual vector whose sum of squares is the least-squares part of the loss."""
        return self.residual_images(f).reshape(-1)

    def other_terms(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        """The non-least-squares terms, weighted."""
        t, w = self.data.image, self.data.weight
        out = {}
        if "l1" in self.terms:
            out["l1"] = self.terms["l1"] * (w[..., None] * (f - t).abs()).sum() / self.norm_l1
        if "log_l1" in self.terms:
            d = torch.log(f.clamp_min(0.0) + self.eps) - self.log_t
            out["log_l1"] = self.terms["log_l1"] * (w[..., None] * d.abs()).sum() / (3.0 * self.wsum)
        if "ssim" in self.terms or "ms_ssim" in self.terms:
            scale = t.max().clamp_min(1e-12)
            a = (f / scale).permute(2, 0, 1)[None]
            b = (t / scale).permute(2, 0, 1)[None]
            if "ssim" in self.terms:
                from kornia.metrics import ssim

                m = ssim(a, b, 7).mean(1)[0]
                out["ssim"] = self.terms["ssim"] * (1.0 - (m * w).sum() / self.wsum)
            if "ms_ssim" in self.terms:
                from kornia.losses import MS_SSIMLoss

                if self._msssim is None:
                    n = min(t.shape[0], t.shape[1])
                    sigmas = tuple(s for s in (0.5, 1.0, 2.0, 4.0, 8.0) if 6 * s <= n) or (0.5,)
                    self._msssim = MS_SSIMLoss(sigmas=sigmas, alpha=1.0, compensation=1.0).to(t.dtype)
                out["ms_ssim"] = self.terms["ms_ssim"] * self._msssim(a, b)
        return out

    def total(self, f: torch.Tensor) -> torch.Tensor:
        r = self.residuals(f)
        loss = (r * r).sum()
        for v in self.other_terms(f).values():
            loss = loss + v
        return loss


class Objective:
    """Unconstrained parameter vector -> fitted image -> residuals / scalar loss.

    Residual vector: the image residuals (``LossFunction``), the ridge on ``u - u_prior``, then the
    priors' standardised residuals times ``sqrt(prior_weight)`` (``priors``)."""

    def __init__(self, model, params, base, data: LevelData, terms: dict[str, float], resolution: int,
                 reg_weight: float = 1e-9, u_prior: torch.Tensor | None = None, log_eps: float = 0.02,
                 priors: list | None = None, prior_weight: float = 0.0):
        self.model, self.params, self.base, self.data = model, params, base, data
        self.loss_fn = LossFunction(terms, data, log_eps)
        self.resolution = int(resolution)
        self.reg_weight = float(reg_weight)
        self.u_prior = None if u_prior is None else u_prior.detach().to(torch.float64)
        self.priors = list(priors or [])
        self.prior_weight = float(prior_weight)
        self.evaluations = 0

    @property
    def least_squares(self) -> bool:
        return self.loss_fn.least_squares

    def with_prior_weight(self, weight: float) -> "Objective":
        self.prior_weight = float(weight)
        return self

    def image(self, u: torch.Tensor):
        state = self.params.unpack(u, self.base)
        img, alpha, _ = self.model.render(state, self.data.width, self.data.height, self.data.level, self.resolution)
        self.evaluations += 1
        return img, alpha

    def _reg(self, u: torch.Tensor) -> torch.Tensor:
        if self.reg_weight <= 0 or self.u_prior is None:
            return u.new_zeros(0)
        return (self.reg_weight ** 0.5) * (u - self.u_prior.to(u.dtype))

    def prior_z(self, u: torch.Tensor) -> torch.Tensor:
        """The priors' standardised residuals (unweighted)."""
        from cloudfit.fit.priors import prior_residuals

        if not self.priors:
            return u.new_zeros(0)
        return prior_residuals(self.priors, self.params.unpack(u, self.base)).to(u.dtype)

    def _prior(self, u: torch.Tensor) -> torch.Tensor:
        if not self.priors or self.prior_weight <= 0:
            return u.new_zeros(0)
        return (self.prior_weight ** 0.5) * self.prior_z(u)

    def residual_images(self, u: torch.Tensor) -> torch.Tensor:
        img, _ = self.image(u)
        return self.loss_fn.residual_images(img)

    def residuals(self, u: torch.Tensor) -> torch.Tensor:
        """Residual vector (image residuals, the ridge, the priors), float64-compatible."""
        img, _ = self.image(u)
        return torch.cat([self.loss_fn.residuals(img).to(u.dtype), self._reg(u), self._prior(u)])

    def num_image_residuals(self) -> int:
        return self.data.image.numel() * sum(1 for k in ("l2", "log_l2") if k in self.loss_fn.terms)

    def num_ridge_residuals(self) -> int:
        return self.params.size if (self.reg_weight > 0 and self.u_prior is not None) else 0

    def num_prior_residuals(self) -> int:
        return len(self.priors) if (self.priors and self.prior_weight > 0) else 0

    def num_residuals(self) -> int:
        return self.num_image_residuals() + self.num_ridge_residuals() + self.num_prior_residuals()

    def loss(self, u: torch.Tensor) -> torch.Tensor:
        img, _ = self.image(u)
        loss = self.loss_fn.total(img).to(u.dtype)
        r = torch.cat([self._reg(u), self._prior(u)])
        return loss + (r * r).sum()

    def image_only_loss(self, u: torch.Tensor) -> float:
        with torch.no_grad():
            img, _ = self.image(u)
            return float(self.loss_fn.total(img))


def relative_rmse(fit: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """RMS(fit - target) / RMS(target) over all channels of the (masked) pixels."""
    if mask is not None:
        fit, target = fit[mask], target[mask]
    return float(np.sqrt(np.mean((fit - target) ** 2)) / max(np.sqrt(np.mean(target ** 2)), 1e-30))


def ssim_value(fit: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None, window: int = 7) -> float:
    """Mean SSIM (kornia) of the images divided by the target's 99.5th percentile and clipped to
    [0, 1] (so a sun in an HDR image does not squash everything else to 0); over the mask if given."""
    from kornia.metrics import ssim

    s = max(float(np.percentile(target, 99.5)), 1e-12)
    a = torch.as_tensor(np.clip(fit / s, 0, 1), dtype=torch.float64).permute(2, 0, 1)[None]
    b = torch.as_tensor(np.clip(target / s, 0, 1), dtype=torch.float64).permute(2, 0, 1)[None]
    m = ssim(a, b, window).mean(1)[0].numpy()
    return float(m[mask].mean()) if mask is not None and mask.any() else float(m.mean())
