""""Safe where" helpers: every division, sqrt, log and pow near zero goes through these so that both
the value and the gradient stay finite (the double-``where`` trick: the unsafe branch never sees a
value whose derivative is infinite)."""

from __future__ import annotations

import torch

EPS = 1e-12


def safe_sqrt(x: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """sqrt(x) for x > eps, 0 otherwise; the gradient is 0 (not inf) where x <= eps."""
    positive = x > eps
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def safe_div(num: torch.Tensor, den: torch.Tensor, eps: float = EPS, fill: float = 0.0) -> torch.Tensor:
    """num / den where |den| > eps, ``fill`` elsewhere, with finite gradients."""
    ok = den.abs() > eps
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.full_like(num * den, fill))


def safe_log(x: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """log(max(x, eps)) with a zero gradient below eps."""
    return torch.log(torch.clamp(x, min=eps))


def safe_pow(base: torch.Tensor, exponent: float, eps: float = EPS) -> torch.Tensor:
    """base**exponent for base clamped to >= eps (for negative exponents near a zero base)."""
    return torch.clamp(base, min=eps) ** exponent


def one_minus_exp_over(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """(1 - exp(-x)) / x, equal to 1 at x = 0, with a series branch near 0 so the gradient is finite."""
    small = x.abs() < eps
    xs = torch.where(small, torch.ones_like(x), x)
    return torch.where(small, 1.0 - 0.5 * x + x * x / 6.0, -torch.expm1(-xs) / xs)
