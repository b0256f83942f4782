"""Phase functions, all normalised so that their integral over the sphere is 1 (units sr^-1).

``cos_theta`` is the cosine of the scattering angle: the angle between the direction light travels
before and after scattering (0 = straight on, forward scattering).

* Henyey-Greenstein (HG):  p = (1 - g^2) / (4 pi (1 + g^2 - 2 g mu)^(3/2)); mean cosine g.
* Cornette-Shanks (CS, the paper's eq. 5, Cornette & Shanks 1992, Appl. Opt. 31, 3152):
  the paper writes F = 3 (1 - g^2) (1 + mu^2) / (2 (2 + g^2) (1 + g^2 - 2 g mu)^(3/2)) with
  (1/4pi) * integral(F) = 1, so p = F / (4 pi). Its mean cosine is **not** g but
  3 g (4 + g^2) / (5 (2 + g^2)) (e.g. g = 0.85 -> 0.885; g = 0.5 -> 0.567); ``cornette_shanks_mean_cosine`` gives it and
  ``cornette_shanks_g_from_mean_cosine`` inverts it. At g = 0 it is exactly Rayleigh.
* Rayleigh: p = 3 (1 + mu^2) / (16 pi).
* The paper's cloud phase function is the mixture ``f_R * Rayleigh + (1 - f_R) * CS`` with f_R = 5 %.
"""

from __future__ import annotations

import math

import torch

from forward.safe import safe_pow
from forward.types import Float, Tensor

PHASE_MODELS = ("cornette_shanks", "henyey_greenstein", "rayleigh", "isotropic")


def henyey_greenstein(cos_theta: Float[Tensor, "*batch"], g: float | Float[Tensor, "*#batch"]) -> Float[Tensor, "*batch"]:
    """Henyey-Greenstein phase function, sr^-1, at ``cos_theta`` (any shape); ``g`` broadcasts
    against it."""
    g = torch.as_tensor(g, dtype=cos_theta.dtype, device=cos_theta.device)
    denom = safe_pow(1.0 + g * g - 2.0 * g * cos_theta, 1.5)
    return (1.0 - g * g) / (4.0 * math.pi * denom)


def cornette_shanks(cos_theta: Float[Tensor, "*batch"], g: float | Float[Tensor, "*#batch"]) -> Float[Tensor, "*batch"]:
    """Cornette-Shanks phase function (paper eq. 5 divided by 4 pi), sr^-1, at ``cos_theta`` (any
    shape); ``g`` broadcasts against it."""
    g = torch.as_tensor(g, dtype=cos_theta.dtype, device=cos_theta.device)
    denom = (2.0 + g * g) * safe_pow(1.0 + g * g - 2.0 * g * cos_theta, 1.5)
    return 3.0 * (1.0 - g * g) * (1.0 + cos_theta * cos_theta) / (8.0 * math.pi * denom)


def rayleigh(cos_theta: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """Rayleigh phase function, sr^-1, elementwise."""
    return 3.0 * (1.0 + cos_theta * cos_theta) / (16.0 * math.pi)


def isotropic(cos_theta: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """Isotropic phase function 1 / (4 pi), sr^-1, in the shape of ``cos_theta``."""
    return torch.full_like(cos_theta, 1.0 / (4.0 * math.pi))


def phase_function(
    cos_theta: Float[Tensor, "*batch"],
    g: float | Float[Tensor, "*#batch"],
    model: str = "cornette_shanks",
    rayleigh_fraction: float | Float[Tensor, "*#batch"] = 0.05,
) -> Float[Tensor, "*batch"]:
    """The cloud phase function: ``rayleigh_fraction * Rayleigh + (1 - rayleigh_fraction) * model``.

    Args:
        cos_theta: cosine of the scattering angle, any shape.
        g: the model's asymmetry parameter (for CS this is the paper's g, not the mean cosine); a
            number or a tensor that broadcasts against ``cos_theta`` (differentiable).
        model: one of ``PHASE_MODELS``.
        rayleigh_fraction: weight of the Rayleigh lobe in [0, 1] (paper: 5 %), like ``g``.
    Returns:
        phase value in sr^-1, in the shape of ``cos_theta``.
    """
    if model == "cornette_shanks":
        lobe = cornette_shanks(cos_theta, g)
    elif model == "henyey_greenstein":
        lobe = henyey_greenstein(cos_theta, g)
    elif model == "rayleigh":
        lobe = rayleigh(cos_theta)
    elif model == "isotropic":
        lobe = isotropic(cos_theta)
    else:
        raise ValueError(f"unknown phase model {model!r}; expected one of {PHASE_MODELS}")
    if isinstance(rayleigh_fraction, (int, float)) and rayleigh_fraction == 0:
        return lobe
    f = torch.as_tensor(rayleigh_fraction, dtype=cos_theta.dtype, device=cos_theta.device)
    return f * rayleigh(cos_theta) + (1.0 - f) * lobe


def cornette_shanks_mean_cosine(g: float | Float[Tensor, "*batch"]) -> float | Float[Tensor, "*batch"]:
    """Mean cosine <cos theta> of the Cornette-Shanks function: 3 g (4 + g^2) / (5 (2 + g^2))."""
    return 3.0 * g * (4.0 + g * g) / (5.0 * (2.0 + g * g))


def cornette_shanks_g_from_mean_cosine(mean_cosine: float, iterations: int = 60) -> float:
    """Invert ``cornette_shanks_mean_cosine`` on g in (-1, 1) by bisection (it is monotone)."""
    if not -0.99999 < mean_cosine < 0.99999:
        raise ValueError(f"mean cosine must lie in (-1, 1), got {mean_cosine}")
    lo, hi = -1.0, 1.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if cornette_shanks_mean_cosine(mid) < mean_cosine:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def mean_cosine(model: str, g: float | Float[Tensor, "..."],
                rayleigh_fraction: float | Float[Tensor, "..."] = 0.0) -> float | Float[Tensor, "..."]:
    """Mean cosine of ``phase_function(., g, model, rayleigh_fraction)`` (Rayleigh's is 0); floats or
    tensors (differentiable; the result has the broadcast shape of ``g`` and ``rayleigh_fraction``)."""
    if model == "cornette_shanks":
        lobe = cornette_shanks_mean_cosine(g)
    elif model == "henyey_greenstein":
        lobe = g
    elif model in ("rayleigh", "isotropic"):
        lobe = 0.0 * g
    else:
        raise ValueError(f"unknown phase model {model!r}; expected one of {PHASE_MODELS}")
    return (1.0 - rayleigh_fraction) * lobe


def sample_henyey_greenstein(u: Float[Tensor, "*batch"], g: float) -> Float[Tensor, "*batch"]:
    """Inverse-CDF samples of cos(theta) for HG from uniform ``u`` in [0, 1) (any shape; for Monte
    Carlo)."""
    if abs(g) < 1e-4:
        return 1.0 - 2.0 * u
    s = (1.0 - g * g) / (1.0 - g + 2.0 * g * u)
    return (1.0 + g * g - s * s) / (2.0 * g)
