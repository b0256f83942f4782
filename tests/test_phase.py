"""Phase functions: normalisation, mean cosine, limits, gradients."""

import math

import pytest
import torch

from forward.phase import (
    cornette_shanks,
    cornette_shanks_g_from_mean_cosine,
    cornette_shanks_mean_cosine,
    henyey_greenstein,
    mean_cosine,
    phase_function,
    rayleigh,
    sample_henyey_greenstein,
)


def _sphere_integral(fn, n=200001):
    # integral over the sphere = 2 pi * integral_{-1}^{1} p(mu) dmu (Simpson on a fine mu grid)
    mu = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    v = fn(mu)
    w = torch.ones(n, dtype=torch.float64)
    w[1:-1:2] = 4
    w[2:-1:2] = 2
    h = 2.0 / (n - 1)
    return 2 * math.pi * float((w * v).sum() * h / 3), 2 * math.pi * float((w * v * mu).sum() * h / 3)


@pytest.mark.parametrize("g", [0.0, 0.3, 0.6, 0.85, 0.95])
@pytest.mark.parametrize("model", ["cornette_shanks", "henyey_greenstein"])
def test_normalised_and_mean_cosine(model, g):
    total, first = _sphere_integral(lambda mu: phase_function(mu, g, model, 0.0))
    assert abs(total - 1.0) < 1e-4
    expected = g if model == "henyey_greenstein" else 3 * g * (4 + g * g) / (5 * (2 + g * g))
    assert abs(first - expected) < 1e-4
    assert abs(first - mean_cosine(model, g)) < 1e-4


def test_rayleigh_mixture_normalised_and_mean_cosine():
    total, first = _sphere_integral(lambda mu: phase_function(mu, 0.85, "cornette_shanks", 0.05))
    assert abs(total - 1.0) < 1e-4
    assert abs(first - 0.95 * cornette_shanks_mean_cosine(0.85)) < 1e-4
    total_r, first_r = _sphere_integral(rayleigh)
    assert abs(total_r - 1.0) < 1e-6 and abs(first_r) < 1e-9


def test_cornette_shanks_mean_cosine_is_not_g():
    # the closed form is checked against quadrature above; here: it differs from g noticeably
    _, numeric = _sphere_integral(lambda mu: cornette_shanks(mu, 0.85))
    assert abs(numeric - 0.85) > 0.03
    g = cornette_shanks_g_from_mean_cosine(0.85)
    assert abs(cornette_shanks_mean_cosine(g) - 0.85) < 1e-9


def test_cornette_shanks_at_zero_is_rayleigh():
    mu = torch.linspace(-1, 1, 11, dtype=torch.float64)
    assert torch.allclose(cornette_shanks(mu, 0.0), rayleigh(mu))


def test_hg_sampling_matches_density():
    u = torch.rand(400000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    mu = sample_henyey_greenstein(u, 0.85)
    assert abs(float(mu.mean()) - 0.85) < 3e-3


def test_phase_gradcheck():
    mu = torch.linspace(-0.99, 0.99, 7, dtype=torch.float64)
    g = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    f = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda g, f: phase_function(mu, g, "cornette_shanks", f), (g, f))
    assert torch.autograd.gradcheck(lambda g: henyey_greenstein(mu, g), (g,))
