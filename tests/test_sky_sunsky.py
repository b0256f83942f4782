"""The angular shape of our clear sky (forward/atmosphere.py) against Mitsuba 3's ``sunsky`` emitter
(the Hosek-Wilkie 2012 model: a fit to brute-force spectral path tracing of a planetary atmosphere,
an independent model and code).

Only the SHAPE is compared: luminance along the solar almucantar (the sun's elevation, azimuth 5..180
degrees from it) and along the principal plane (the sun's vertical, horizon to zenith to the opposite
horizon), more than 5 degrees from the sun, with each model's own scale removed: the statistic is the
standard deviation of log(ours / Hosek-Wilkie) along the profile (0.05 = the two profiles' shapes
differ by ~5 % rms). Hosek-Wilkie at turbidity 2 (of 1.5 / 2 / 3 / 4 the best match to our default,
very clear, aerosol: Bruneton 2017's 5e-3 optical depth), ground albedo 0.1.

Measured (sun elevation 10 / 30 / 50 degrees): almucantar 0.046 / 0.044 / 0.044, principal plane
0.101 / 0.077 / 0.094; ours is darkest on the principal plane 88 / 76 / 68 degrees from the sun, Hosek-
Wilkie 84 / 72 / 56. Bounds: 0.07 (almucantar) and 0.12 (principal plane). What they catch (measured
in the same way): a Mie asymmetry of 0.5 or 0.95 instead of 0.8 (almucantar 0.08-0.24), 10x the aerosol
(0.4), the sun's azimuth mirrored (0.34-0.61), the sun's elevation off by 10 degrees (principal plane
0.13-0.21), Hosek-Wilkie at turbidity 3 (0.12-0.19)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

mi = pytest.importorskip("mitsuba")

from forward.atmosphere import default_atmosphere, sky_radiance  # noqa: E402

LUMA = np.array([0.2126, 0.7152, 0.0722])
TURBIDITY, ALBEDO = 2.0, 0.1


def _unit(el_deg, az_deg) -> np.ndarray:
    el, az = np.radians(el_deg), np.radians(az_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


@pytest.fixture(scope="module")
def hosek_wilkie():
    prev = mi.variant()
    mi.set_variant("scalar_rgb")
    try:
        mi.load_dict({"type": "sunsky", "sun_direction": [0.0, 0.5, 0.8]})
    except RuntimeError as e:  # sunsky is a recent plugin (not in every Mitsuba >= 3.5)
        pytest.skip(f"this Mitsuba has no sunsky emitter: {e}")

    def luminance(sun, dirs):
        e = mi.load_dict({"type": "sunsky", "sun_direction": [float(v) for v in sun], "turbidity": TURBIDITY,
                          "albedo": ALBEDO, "sun_scale": 0.0})  # sky only, no sun disc
        out = []
        for d in dirs:
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(*[float(-v) for v in d])  # an infinite emitter is seen along -wi
            out.append(np.array(e.eval(si)) @ LUMA)
        return np.array(out)

    yield luminance
    if prev is not None:
        mi.set_variant(prev)


def _ours(sun, dirs):
    rgb = sky_radiance(torch.tensor(dirs, dtype=torch.float32), torch.tensor(sun, dtype=torch.float32), 0.0, ALBEDO,
                       default_atmosphere())
    return (rgb.double().numpy() @ LUMA)


def test_sunsky_convention_is_ours(hosek_wilkie):
    """Mitsuba's sunsky has +z up, like our world: nothing below the horizon, and the horizon under
    the sun brighter than the horizon opposite it (so a mirrored or Y-up export would show here)."""
    sun = _unit(30.0, 40.0)
    lum = hosek_wilkie(sun, np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], _unit(2.0, 40.0), _unit(2.0, 220.0)]))
    assert lum[0] == 0.0 and lum[1] > 0
    assert lum[2] > 1.2 * lum[3]  # measured 1.35


@pytest.mark.parametrize("sun_el", [10.0, 30.0, 50.0])
def test_sky_shape_matches_hosek_wilkie(hosek_wilkie, sun_el):
    sun = _unit(sun_el, 25.0)  # an azimuth off the axes
    az = np.arange(5.0, 181.0, 5.0)
    almucantar = _unit(np.full_like(az, sun_el), 25.0 + az)
    p = np.arange(2.0, 179.0, 4.0)  # position along the principal plane: elevation p, then 180 - p beyond the zenith
    plane = np.where(p[:, None] <= 90, _unit(p, np.full_like(p, 25.0)), _unit(180.0 - p, np.full_like(p, 205.0)))
    keep = np.abs(p - sun_el) > 5
    p, plane = p[keep], plane[keep]
    for name, dirs, bound in (("almucantar", almucantar, 0.07), ("principal plane", plane, 0.12)):
        ours, ref = _ours(sun, dirs), hosek_wilkie(sun, dirs)
        assert (ours > 0).all() and (ref > 0).all()
        shape = float(np.std(np.log(ours / ref)))
        assert shape < bound, f"sun {sun_el} deg, {name}: rms log shape difference {shape:.3f} (bound {bound})"
        if name == "principal plane":  # the darkest point, ~90 degrees from the sun in a Rayleigh sky
            d_ours, d_ref = p[ours.argmin()] - sun_el, p[ref.argmin()] - sun_el
            assert 55 <= d_ours <= 95 and abs(d_ours - d_ref) <= 15, (d_ours, d_ref)
