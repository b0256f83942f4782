"""Multiple scattering (paper section 3.4 reference pattern, diffusion, auto): implementation and
physics checks. Measured numbers: docs/multiple-scattering.md, docs/data/ms_failure_maps.csv."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from forward.camera import PinholeCamera
from forward.grid import slab_grid
from forward.lights import ConstantSky, Medium, Sun
from forward.reference_pattern import apply_reference_pattern, build_reference_pattern
from forward.render import RenderSettings, render


def _hg(c, g):
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * c) ** 1.5)


def _unit(v):
    return v / v.norm()


# ---------------------------------------------------------------------------------------------------
# (a) implementation: the pattern's 2nd order is the voxel-pair double sum
# ---------------------------------------------------------------------------------------------------


def _form_factor_points(o, h):
    """Sub-voxel integration points of the code's modified form factor: m^3 sub-voxels with m = 4
    for |o|_inf <= 1, m = 2 for |o|_inf <= 2, the voxel centre beyond (h^3 / r^2)."""
    inf = max(abs(v) for v in o)
    m = 4 if inf <= 1 else (2 if inf <= 2 else 1)
    f = [(k + 0.5) / m - 0.5 for k in range(m)]
    return [((o[0] + a) * h, (o[1] + b) * h, (o[2] + c) * h) for a in f for b in f for c in f], h**3 / m**3


def _brute_force_j2(sigma, t_sun, h, s, r, g, albedo):
    """J2(P) = albedo^2 sum_Q FF(Q - P) p(theta_Q) p(theta_P) sigma(Q) T_sun(Q) exp(-tau(Q -> P)), with
    the optical depth by the code's rule (segment length x mean sigma at max(|o|_inf, 1) midpoints
    rounded to voxels). Written from the propagation directions: the sun's light travels along -s,
    from Q to P along (P - Q)/|P - Q|, to the eye along -r."""
    n = sigma.shape
    out = torch.zeros(n, dtype=torch.float64)
    for P in itertools.product(*(range(k) for k in n)):
        acc = 0.0
        for Q in itertools.product(*(range(k) for k in n)):
            o = [Q[i] - P[i] for i in range(3)]
            pts, dv = _form_factor_points(o, h)
            d = torch.tensor(pts, dtype=torch.float64)  # sub-voxel points of Q relative to P's centre
            dist = d.norm(dim=-1)
            mid = -d / dist[:, None]  # propagation Q -> P
            ff = float((dv / dist**2 * _hg(mid @ (-s), g) * _hg(mid @ (-r), g)).sum())
            if any(o):
                L = math.sqrt(sum(v * v for v in o)) * h
                m = max(max(abs(v) for v in o), 1)
                tau = 0.0
                for k in range(m):
                    q = [int(torch.round(torch.tensor(o[i] * (k + 0.5) / m))) for i in range(3)]
                    idx = [P[i] + q[i] for i in range(3)]
                    inside = all(0 <= idx[i] < n[i] for i in range(3))
                    tau += float(sigma[tuple(idx)]) if inside else 0.0
                att = math.exp(-tau * L / m)
            else:
                att = 1.0
            acc += ff * float(sigma[Q] * t_sun[Q]) * att
        out[P] = albedo**2 * acc
    return out


def test_pattern_second_order_equals_brute_force_double_sum():
    gen = torch.Generator().manual_seed(3)
    n, h, g, albedo = 4, 0.05, 0.6, 0.97
    sigma = 8.0 + 4.0 * torch.rand(n, n, n, generator=gen, dtype=torch.float64)
    t_sun = 0.2 + 0.8 * torch.rand(n, n, n, generator=gen, dtype=torch.float64)
    s = _unit(torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64))
    r = _unit(torch.tensor([-0.2, 0.9, -0.1], dtype=torch.float64))
    # sample space 7^3 covers every pair of the 4^3 grid; r close to 1 keeps (essentially) all paths
    pat = build_reference_pattern(float(sigma.mean()), (h, h, h), s, r, torch.tensor(albedo, dtype=torch.float64),
                                  torch.tensor(g, dtype=torch.float64), "henyey_greenstein", 0.0, size=7,
                                  ratio=1 - 1e-12, max_order=2)
    assert pat.stats["kept2"] == pat.stats["paths2"] == 343
    j2, _ = apply_reference_pattern(sigma, t_sun, (h, h, h), pat, correction="none")
    ref = _brute_force_j2(sigma, t_sun, h, s, r, g, albedo)
    assert torch.allclose(j2, ref, rtol=1e-9, atol=0)
    # the default "rescale" divides by the realised share (here 1 to 1e-12)
    j2r, _ = apply_reference_pattern(sigma, t_sun, (h, h, h), pat)
    assert torch.allclose(j2r, ref, rtol=1e-9, atol=0)


# ---------------------------------------------------------------------------------------------------
# (b) physics: slab against the exact slab Monte Carlo
# ---------------------------------------------------------------------------------------------------


def _camera(mu, phi):
    """Camera seeing light that leaves the slab along (mu, phi) in slab_radiance's convention."""
    sn = math.sqrt(1 - mu * mu)
    dv = torch.tensor([sn * math.cos(phi + math.pi), sn * math.sin(phi + math.pi), mu])
    c = torch.tensor([0.0, 0.0, 0.5])
    return PinholeCamera(c + 4 * dv, c, torch.tensor([0.0, 1.0, 0.0]), 2.0, 3, 3)


_SUN = Sun(torch.tensor([math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))]), torch.ones(3))

# slab_radiance(tau, 0.99, 0.85, "henyey_greenstein", mu0=0.5, ..., n_photons=200_000, seed=7,
# max_order=4) (experiments/ms_failure_maps.py, docs/data/ms_failure_maps.csv; tau 10 with
# n_photons=200_000 as well). Renderer: h = 1/16 km, 3 x 3 km slab, ms_downsample 2, size 11, r 0.8.
#
# What is asserted: the signed relative error (renderer - MC) / MC of the centre pixels' 2nd order,
# 3rd order and hybrid (reference_pattern+diffusion) total. These are KNOWN errors of the method, not
# tolerances: docs/multiple-scattering.md, "Slabs: where each method fails" (reference_pattern+diffusion
# table: tau 2 T30 -56 %, R150 +43 %; tau 10 R150 +33 %, R180 +17 %; the pattern's 2nd order 14-40 %
# low and its 3rd order -10 to -63 %), per order in the err_o2 / err_o3 columns of
# docs/data/ms_failure_maps.csv (within 0.3 points of the values here). The renderer is deterministic
# and the MC numbers are fixed, so the error must lie within ERR_WINDOW of the measured value on BOTH
# sides: a regression and an unexplained improvement both fail; a deliberate change updates the
# numbers here and in the doc. The window (2 points) covers float32 / thread-count differences (the
# 3 x 3 centre pixels themselves spread by 0.3 %); it is about the MC's own 1-sigma (o2 1.7-2.6 %,
# o3 2.3-2.9 %, total 0.3-0.8 % relative), below which a change is not resolved against this MC.
ERR_WINDOW = 0.02
SLAB_CASES = {
    # tau 2, reflection at 150 deg: MC o2 0.0015103 +- 2.6e-5, o3 0.0016507 +- 3.7e-5, total 0.015787 +- 1.2e-4;
    # measured: o2 -14.4 %, o3 -31.7 %, hybrid total +42.9 % (before the diffusion's face-flux fix: +131 %;
    # thin cloud: diffusion does not hold)
    "tau2_R150": dict(tau=2.0, mu=math.cos(math.radians(30)), phi=math.pi, mc_o2=0.0015103, mc_o3=0.0016507,
                      mc_total=0.015787, err_o2=-0.144, err_o3=-0.317, err_total=0.429),
    # tau 2, transmission at 30 deg: MC o2 0.04309 +- 2.4e-4, o3 0.04405 +- 2.5e-4, total 0.18172 +- 5.3e-4;
    # measured: o2 -23.1 %, o3 -38.7 %, hybrid total -56.3 % (forward transmission: not diffusion's regime)
    "tau2_T30": dict(tau=2.0, mu=-math.cos(math.radians(30)), phi=0.0, mc_o2=0.04309, mc_o3=0.04405,
                     mc_total=0.18172, err_o2=-0.231, err_o3=-0.387, err_total=-0.563),
    # tau 10, reflection at 150 deg: MC o2 0.0015282 +- 2.7e-5, o3 0.0017201 +- 3.6e-5, total 0.054674 +- 3.1e-4;
    # measured: o2 -36.2 %, o3 -18.6 %, hybrid total +32.6 % (before the face-flux fix: +142 %)
    "tau10_R150": dict(tau=10.0, mu=math.cos(math.radians(30)), phi=math.pi, mc_o2=0.0015282, mc_o3=0.0017201,
                       mc_total=0.054674, err_o2=-0.362, err_o3=-0.186, err_total=0.326),
    # tau 10, back-scattering (180 deg): MC o2 0.0018908 +- 5.0e-5, o3 0.0021304 +- 6.2e-5, total 0.057876 +- 4.6e-4;
    # measured: o2 -39.5 %, o3 -30.0 %, hybrid total +17.4 % (before the face-flux fix: +94 %)
    "tau10_R180": dict(tau=10.0, mu=0.5, phi=math.pi, mc_o2=0.0018908, mc_o3=0.0021304,
                       mc_total=0.057876, err_o2=-0.395, err_o3=-0.300, err_total=0.174),
}


@pytest.mark.parametrize("case", sorted(SLAB_CASES))
def test_slab_order_errors_match_measured(case):
    c = SLAB_CASES[case]
    med = Medium(c["tau"], 0.99, 0.85, "henyey_greenstein", 0.0)
    out = render(slab_grid(), med, _SUN, ConstantSky(torch.zeros(3)), _camera(c["mu"], c["phi"]),
                 RenderSettings(multiple_scattering="reference_pattern+diffusion"))
    comp = {k: float(v[1, 1].mean()) for k, v in out.components.items()}
    o2, o3 = comp["sun_order2"], comp["sun_order3"]
    total = comp["sun_single"] + o2 + o3 + comp["sun_beyond_3rd"]
    for name, val, ref, measured in (("order2", o2, c["mc_o2"], c["err_o2"]), ("order3", o3, c["mc_o3"], c["err_o3"]),
                                     ("hybrid total", total, c["mc_total"], c["err_total"])):
        err = (val - ref) / ref
        assert measured - ERR_WINDOW < err < measured + ERR_WINDOW, (
            f"{case} {name}: error {err:+.3f}, measured {measured:+.3f} (docs/multiple-scattering.md): "
            f"{'worse' if abs(err) > abs(measured) else 'better'} than measured; update the doc if intended")


# ---------------------------------------------------------------------------------------------------
# (d) stochastic n1 selection
# ---------------------------------------------------------------------------------------------------


def test_stochastic_selection_is_unbiased_over_seeds():
    gen = torch.Generator().manual_seed(5)
    n, h = 8, 0.05
    sigma = 10.0 * (0.5 + torch.rand(n, n, n, generator=gen, dtype=torch.float64))
    t_sun = torch.rand(n, n, n, generator=gen, dtype=torch.float64)
    s = _unit(torch.tensor([0.5, 0.0, 0.87], dtype=torch.float64))
    r = _unit(torch.tensor([0.0, 1.0, -0.2], dtype=torch.float64))
    pat = build_reference_pattern(10.0, (h, h, h), s, r, torch.tensor(0.99, dtype=torch.float64),
                                  torch.tensor(0.85, dtype=torch.float64), "henyey_greenstein", 0.0, size=7,
                                  ratio=0.8)
    full2, full3 = apply_reference_pattern(sigma, t_sun, (h, h, h), pat)
    inner = (slice(2, -2),) * 3  # away from the zero padding
    seeds = 60
    # n1 = half the kept paths of the order under test; the few heaviest paths carry 10-25 % each,
    # so single draws scatter by ~+-30 %; the mean over 60 seeds must lie within 3 standard errors
    # of the seeds' spread (+0.5 %), and that standard error must be small enough to mean something
    for order, n1 in ((2, pat.stats["kept2"] // 2), (3, pat.stats["kept3"] // 2)):
        full = (full2, full3)[order - 2][inner].mean()
        vals = torch.tensor([
            float(apply_reference_pattern(sigma, t_sun, (h, h, h), pat, n1=n1, seed=seed)[order - 2][inner].mean() / full)
            for seed in range(seeds)])
        err, se = float(vals.mean() - 1), float(vals.std() / math.sqrt(seeds))
        assert float(vals.std()) > 0.01  # the selection really is random
        assert se < 0.06 and abs(err) < 3 * se + 0.005, (order, n1, err, se)
    # a single draw is noticeably off (the average is what is unbiased), and the paper's printed
    # I r n2 / n1 is low by r^2 / share with respect to the rescaled estimate
    p2, _ = apply_reference_pattern(sigma, t_sun, (h, h, h), pat, correction="paper")
    ratio = float(p2[inner].mean() / full2[inner].mean())
    assert ratio == pytest.approx(pat.stats["ratio"] * pat.stats["kept2_share"], rel=1e-6)


def test_pattern_ranking_is_finite_in_optically_thick_voxels():
    """At 90 km^-1 on 1/8 km voxels (a tau-100 slab on the coarse grid) the uniform-space ranking must
    not overflow in float32: the kept share is r, not 0 (a nan total made the 3rd order 1e11x too
    bright through the rescale)."""
    h = 0.125
    s = _unit(torch.tensor([math.sin(math.radians(60)), 0.0, 0.5]))
    r = _unit(torch.tensor([0.0, -0.5, -0.866]))
    pat = build_reference_pattern(88.9, (h, h, h), s, r, torch.tensor(0.99), torch.tensor(0.85), "henyey_greenstein", 0.0)
    st = pat.stats
    assert math.isfinite(st["total3_uniform"]) and math.isfinite(st["total2_uniform"])
    assert st["kept3_share"] == pytest.approx(0.8, abs=0.02) and st["kept2_share"] == pytest.approx(0.8, abs=0.05)
    assert torch.isfinite(pat.weight3).all() and torch.isfinite(pat.weight2).all()
