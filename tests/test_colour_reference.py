"""forward/colour.py (and the sRGB transfer curve of cloudfit/imageio.py) against colour-science, an
independent implementation with its own copies of the data: the CIE 1931 2-degree observer (CVRL's
1 nm table), IEC 61966-2-1 sRGB, CIE D65 (1 nm) and the ASTM G-173 extraterrestrial spectrum at its
native 0.5 / 1 nm. Each tolerance says what limits the agreement (usually our tables' resolution:
5 nm CMF nodes interpolated linearly, 10 nm solar bins, the standard's 4-decimal matrices)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

colour = pytest.importorskip("colour", minversion="0.4.4")  # colour-science (not PyPI's older "colour")

from cloudfit.imageio import linear_to_srgb, srgb_to_linear  # noqa: E402
from forward import colour as C  # noqa: E402

F64 = torch.float64
CMFS = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
VIS = colour.SpectralShape(380, 780, 1)  # our integration range


def _astm_g173_etr():
    """ASTM G-173 ETR, 0.5 nm below 400 nm and 1 nm above, as colour-science ships it (under its
    plotting datasets; the module imports matplotlib, one of our dependencies)."""
    from colour.plotting.datasets.astm_g_173 import SD_ASTMG173_ETR

    return SD_ASTMG173_ETR.copy()


def _sd_xyz(sd) -> np.ndarray:
    """colour-science's tristimulus values, k = 1 (plain integral, W m^-2 [sr^-1])."""
    return np.asarray(colour.sd_to_XYZ(sd, CMFS.copy().align(VIS), method="Integration", k=1))


def _our_xyz(sd) -> np.ndarray:
    """Ours for the same spectral distribution, undoing the 'TOA sun Y = 1' normalisation."""
    return C.spectrum_to_xyz(torch.tensor(sd.values, dtype=F64), sd.wavelengths).numpy() * C.sun_toa_y_integral()


def _xy(xyz) -> np.ndarray:
    xyz = np.asarray(xyz)
    return xyz[..., :2] / xyz.sum(-1, keepdims=True)


# ----------------------------------------------------------------------------- CIE 1931 tables
def test_cmf_nodes_equal_colour_science_table():
    """Our 5 nm nodes are the CIE 15:2004 / CVRL values; colour's 1 nm table passes through them."""
    tab = np.array(C.CIE1931_2DEG_5NM)
    assert tab[0, 0] == 360 and tab[-1, 0] == 830 and np.all(np.diff(tab[:, 0]) == 5)
    np.testing.assert_allclose(tab[:, 1:], CMFS[tab[:, 0]], rtol=0, atol=1e-9)  # measured 1.3e-15


def test_cmf_between_nodes_within_linear_interpolation_error():
    """At 1 nm steps our linear interpolation of the 5 nm nodes differs from the CIE's 1 nm table by
    no more than linear interpolation can: h^2 / 8 |f''|, with f'' h^2 estimated by the table's second
    differences at the four nodes around the point (factor 1.5: f'' varies within a 5 nm interval;
    measured ratio up to 1.11, x at 418 nm). Largest errors: 0.0033 (x), 0.0022 (y), 0.0162 (z,
    418 nm), 0.3 / 0.2 / 0.9 % of each function's peak."""
    tab = np.array(C.CIE1931_2DEG_5NM)
    f = tab[:, 1:]
    d2 = np.zeros_like(f)
    d2[1:-1] = np.abs(f[2:] - 2 * f[1:-1] + f[:-2])
    lam = np.arange(360.0, 830.0, 1.0)
    k = ((lam - 360.0) // 5).astype(int)  # interval [node k, node k + 1]
    around = np.stack([d2[np.clip(k + o, 0, len(f) - 1)] for o in (-1, 0, 1, 2)]).max(0)
    bound = 1.5 * around / 8 + 1e-7
    err = np.abs(C.cie_cmf(lam, dtype=F64).numpy() - CMFS[lam])
    assert (err <= bound).all(), (lam[(err > bound).any(1)], err.max(0))
    peak = f.max(0)
    assert (err.max(0) < 0.01 * peak).all()
    # zero outside the table (CIE: not defined; colour-science: no values) and exact at the ends
    assert C.cie_cmf([359.0, 831.0], dtype=F64).abs().max() == 0


def test_wyman_fit_error_as_documented():
    """forward/colour.py documents the Wyman-Sloan-Shirley fit's max error on the 5 nm nodes
    380..780 nm as 0.0146 / 0.0070 / 0.0238: measured here against colour's table (to the 4 digits)."""
    lam = np.arange(380.0, 780.5, 5.0)
    err = np.abs(C.cie_cmf_wyman(torch.tensor(lam, dtype=F64)).numpy() - CMFS[lam]).max(0)
    np.testing.assert_allclose(err, [0.0146, 0.0070, 0.0238], atol=6e-5)


# ----------------------------------------------------------------------------- sRGB
def test_xyz_to_srgb_matrix():
    cs = colour.RGB_COLOURSPACES["sRGB"]
    M = C.xyz_to_linear_srgb_matrix(F64).numpy()
    # the standard's printed 4-decimal matrix, which colour-science also uses
    np.testing.assert_array_equal(M, cs.matrix_XYZ_to_RGB)
    # the matrix derived from the primaries and the D65 white (0.3127, 0.3290) without rounding:
    # the standard's values were computed from rounded intermediates, up to 3.7e-4 off (-0.9689 vs
    # -0.96927); 5e-4 is that rounding, a wrong or transposed matrix is off by > 0.1
    derived = np.linalg.inv(colour.normalised_primary_matrix(cs.primaries, cs.whitepoint))
    np.testing.assert_allclose(M, derived, rtol=0, atol=5e-4)
    # D65 white (Y = 1) is RGB (1, 1, 1) to the matrix's rounding
    np.testing.assert_allclose(M @ colour.xy_to_XYZ(cs.whitepoint), 1.0, atol=3e-4)  # measured 1.6e-4
    rng = np.random.default_rng(0)
    xyz = rng.random((200, 3))
    np.testing.assert_allclose(C.xyz_to_rgb(torch.tensor(xyz)).numpy(), colour.XYZ_to_RGB(xyz, "sRGB"), rtol=0,
                               atol=1e-12)
    # rgb -> xyz: ours inverts the XYZ -> RGB matrix, colour uses the standard's own 4-decimal RGB -> XYZ
    # matrix; the two printed matrices are inverses only to 4e-5 (|M M' - I|), measured 4.2e-5
    rgb = rng.random((200, 3))
    np.testing.assert_allclose(C.rgb_to_xyz(torch.tensor(rgb)).numpy(), colour.RGB_to_XYZ(rgb, "sRGB"), rtol=0,
                               atol=1e-4)
    ref_xy = colour.XYZ_to_xy(colour.RGB_to_XYZ(rgb, "sRGB"))
    np.testing.assert_allclose(C.chromaticity_xy(torch.tensor(rgb)).numpy(), ref_xy, rtol=0, atol=5e-5)  # measured 9e-6


def test_luminance_weights():
    cs = colour.RGB_COLOURSPACES["sRGB"]
    rgb = np.random.default_rng(1).random((200, 3))
    ours = C.luminance(torch.tensor(rgb)).numpy()
    # BT.709 / IEC 61966-2-1's Y row (0.2126, 0.7152, 0.0722) exactly
    np.testing.assert_allclose(ours, rgb @ cs.matrix_RGB_to_XYZ[1], rtol=0, atol=1e-12)
    # and the luminance derived from the primaries (0.2126729, 0.7151522, 0.0721750): 4-decimal rounding
    np.testing.assert_allclose(ours, colour.RGB_luminance(rgb, cs.primaries, cs.whitepoint), rtol=0, atol=1e-4)


def test_srgb_transfer_curve():
    # dense, with points on both sides of the knees (0.0031308 linear, 0.04045 encoded)
    x = np.unique(np.concatenate([np.linspace(0.0, 1.0, 20001), 0.0031308 + np.linspace(-1e-6, 1e-6, 21),
                                  0.04045 + np.linspace(-1e-6, 1e-6, 21)]))
    np.testing.assert_allclose(linear_to_srgb(x), colour.models.eotf_inverse_sRGB(x), rtol=0, atol=1e-12)
    # decoding: the standard's knee is 0.04045; colour-science puts it at 12.92 x 0.0031308 = 0.040449936,
    # so the two branches differ (by <= 2.3e-9, the curve's own jump) only between those two values
    gap = (x > 12.92 * 0.0031308) & (x <= 0.04045)
    assert gap.sum() > 0
    np.testing.assert_allclose(srgb_to_linear(x[~gap]), colour.models.eotf_sRGB(x[~gap]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(srgb_to_linear(x[gap]), colour.models.eotf_sRGB(x[gap]), rtol=0, atol=3e-9)
    assert srgb_to_linear(np.array([0.04045]))[0] == pytest.approx(0.04045 / 12.92, abs=1e-15)  # IEC: linear branch
    codes = np.arange(256) / 255.0
    np.testing.assert_allclose(srgb_to_linear(codes), colour.models.eotf_sRGB(codes), rtol=0, atol=1e-12)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(codes)), codes, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- spectra -> colour
@pytest.mark.parametrize("name", ["D65", "bb2000", "bb3000", "bb5778", "bb10000"])
def test_smooth_spectra_tristimulus(name):
    """XYZ of smooth spectra: only the CMF interpolation (5 nm linear vs the CIE's 1 nm table) and the
    quadrature (trapezoid vs colour's sum) differ. The interpolation errors alternate in sign (up to
    0.9 % of the peak at single wavelengths, see above) and cancel in the integral: measured <= 1.8e-4
    relative except Z of a 2000 K black body (7.8e-4, Z there is small). Tolerance 1e-3 relative,
    chromaticity 1e-4."""
    if name == "D65":
        sd = colour.SDS_ILLUMINANTS["D65"].copy().align(VIS)
    else:
        sd = colour.sd_blackbody(float(name[2:]), VIS)
    ref, ours = _sd_xyz(sd), _our_xyz(sd)
    np.testing.assert_allclose(ours, ref, rtol=1e-3)
    np.testing.assert_allclose(_xy(ours), _xy(ref), rtol=0, atol=1e-4)


def test_d65_spectrum_is_srgb_white():
    """CIE D65's spectrum through our CMFs and matrix is neutral (sRGB's white point); its chromaticity
    is colour-science's D65 (0.3127, 0.3290; ours from the 1 nm spectrum: 0.31276, 0.32907)."""
    sd = colour.SDS_ILLUMINANTS["D65"].copy().align(VIS)
    rgb = C.spectrum_to_rgb(torch.tensor(sd.values, dtype=F64), sd.wavelengths).numpy()
    np.testing.assert_allclose(rgb / rgb[1], 1.0, atol=1e-3)  # measured r/g 0.99992, b/g 0.99931
    xy = C.chromaticity_xy(torch.tensor(rgb)).numpy()
    np.testing.assert_allclose(xy, colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"], rtol=0,
                               atol=1e-4)


# ----------------------------------------------------------------------------- the sun
def test_solar_table_is_astm_g173_binned():
    """SOLAR_IRRADIANCE_TOA_10NM[i] is the mean of the ASTM G-173 ETR samples in [360 + 10 i, 370 + 10 i)
    nm (0.5 nm samples below 400 nm, 1 nm above), printed to 6 significant digits (measured 3.5e-6)."""
    sd = _astm_g173_etr()
    w, v = sd.wavelengths, sd.values
    starts = C.SOLAR_TABLE_START_NM + C.SOLAR_TABLE_STEP_NM * np.arange(len(C.SOLAR_IRRADIANCE_TOA_10NM))
    ref = np.array([v[(w >= lo) & (w < lo + 10)].mean() for lo in starts])
    np.testing.assert_allclose(np.array(C.SOLAR_IRRADIANCE_TOA_10NM), ref, rtol=1e-5)


def test_sun_colour_with_our_binning_equals_colour_science():
    """The TOA sun's colour and luminance by colour-science from its own ASTM G-173 data, binned like
    ours (10 nm bin means at the bin centres, linear in between, 1 nm midpoints 380..780 nm): only the
    CMF interpolation differs (measured: RGB 7e-5, xy 9e-6, Y integral 2e-5 relative)."""
    sd = _astm_g173_etr()
    w, v = sd.wavelengths, sd.values
    centres = 365.0 + 10.0 * np.arange(48)
    bins = np.array([v[(w >= c - 5) & (w < c + 5)].mean() for c in centres])
    lam = 380.5 + np.arange(400.0)
    X = (np.interp(lam, centres, bins)[:, None] * CMFS[lam]).sum(0)
    assert C.sun_toa_y_integral() == pytest.approx(X[1], rel=2e-4)
    rgb = colour.XYZ_to_RGB(X / X[1], "sRGB")
    np.testing.assert_allclose(C.sun_rgb_toa(F64).numpy(), rgb, rtol=5e-4)
    np.testing.assert_allclose(C.chromaticity_xy(C.sun_rgb_toa(F64)).numpy(), _xy(X), rtol=0, atol=5e-5)


def test_sun_colour_against_full_resolution_spectrum():
    """The TOA sun from ASTM G-173 at its native 0.5 / 1 nm (colour.sd_to_XYZ) against ours (10 nm bin
    means, linear between bin centres, which smooths the Fraunhofer lines: H and K at 393 / 397 nm, the
    G band at 430 nm). Measured: colour x, y = (0.32338, 0.33266), ours (0.32363, 0.33314), i.e.
    +2.5e-4 / +4.8e-4; linear sRGB (Y = 1) colour (1.0975, 0.9768, 0.9430), ours (1.0973, 0.9773,
    0.9391): blue -0.41 %; Y +0.06 %. Tolerances: 1e-3 in x, y (below a just-noticeable difference
    near white, ~3e-3), 1 % per RGB channel, 0.2 % in Y and the lux value. The documented numbers
    (forward/colour.py: RGB (1.097, 0.977, 0.939), x, y = 0.3236, 0.3331, 1.33e5 lux) are checked too."""
    with warnings.catch_warnings():  # "not uniform": colour takes it at 1 nm, the data's own samples
        warnings.simplefilter("ignore")
        sd = _astm_g173_etr().align(colour.SpectralShape(360, 830, 1))
    XYZ = np.asarray(colour.sd_to_XYZ(sd, CMFS, method="Integration", k=1))
    ours = C.sun_rgb_toa(F64).numpy()
    np.testing.assert_allclose(C.chromaticity_xy(torch.tensor(ours)).numpy(), _xy(XYZ), rtol=0, atol=1e-3)
    np.testing.assert_allclose(ours, colour.XYZ_to_RGB(XYZ / XYZ[1], "sRGB"), rtol=1e-2)
    assert C.sun_toa_y_integral() == pytest.approx(XYZ[1], rel=2e-3)
    assert C.SUN_TOA_ILLUMINANCE_LUX == pytest.approx(683.0 * XYZ[1], rel=2e-3)
    # the values forward/colour.py's docstring states
    np.testing.assert_allclose(ours, [1.097, 0.977, 0.939], atol=6e-4)
    np.testing.assert_allclose(C.chromaticity_xy(torch.tensor(ours)).numpy(), [0.3236, 0.3331], atol=6e-5)
    assert C.SUN_TOA_ILLUMINANCE_LUX == pytest.approx(1.33e5, rel=4e-3)
    assert float(C.luminance(torch.tensor(ours))) == pytest.approx(1.0, abs=1e-4)  # Y = 1 by the units
