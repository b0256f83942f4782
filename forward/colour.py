"""Colour science for the spectral sky: CIE 1931 colour matching functions, XYZ -> linear sRGB, and
the solar spectrum at the top of the atmosphere (TOA). Torch only (the tables are Python tuples).

Units and normalisation (used by ``forward.atmosphere`` and everything it returns):

* spectra are in W m^-2 nm^-1 (irradiance) or W m^-2 sr^-1 nm^-1 (radiance), wavelengths in nm;
* ``spectrum_to_xyz`` / ``spectrum_to_rgb`` integrate ``S(lambda) * cmf(lambda) d lambda`` and scale the
  result by ``1 / Y_sun_toa`` where ``Y_sun_toa = integral E_toa(lambda) ybar(lambda) d lambda`` over
  380..780 nm: **one unit of luminance Y is the illuminance of the TOA sun at normal incidence**
  (683 lm/W x 195.0 W m^-2 = 1.33e5 lux with these tables, see ``SUN_TOA_ILLUMINANCE_LUX``);
  the TOA sun's own RGB is therefore ``sun_rgb_toa()`` with Y = 1, (1.097, 0.977, 0.939): the sun
  is a little warmer than the sRGB D65 white (chromaticity x, y = 0.3236, 0.3331);
* RGB is linear sRGB (ITU-R BT.709 primaries, D65 white), no chromatic adaptation.

Sources:

* ``CIE1931_2DEG_5NM``: CIE 1931 2-degree standard observer, 5 nm steps 360..830 nm, from the CVRL
  table ``ciexyz31.txt`` (http://www.cvrl.org/database/data/cmfs/ciexyz31.txt, the CIE 15:2004
  values; the same table Bruneton's precomputed_atmospheric_scattering/atmosphere/model.cc uses).
  Linearly interpolated between the 5 nm nodes, zero outside 360..830 nm.
* ``cie_cmf_wyman``: the multi-lobe piecewise-Gaussian fit of Wyman, Sloan & Shirley, "Simple
  Analytic Approximations to the CIE XYZ Color Matching Functions", JCGT 2(2), 2013 (eq. 2). Measured
  against the table (``cmf_fit_error``): max |error| 0.0146 (x), 0.0070 (y), 0.0238 (z) on the 5 nm
  nodes 380..780 nm, i.e. 1.4 % / 0.7 % / 1.3 % of each function's peak; the TOA sun's sRGB differs by
  < 0.1 % per channel. The table is the default; the fit is kept for comparison.
* ``XYZ_TO_LINEAR_SRGB``: IEC 61966-2-1:1999 (sRGB), the 4-decimal matrix of the standard.
* ``SOLAR_IRRADIANCE_TOA_10NM``: ASTM G-173-03 extraterrestrial (ETR) spectrum, W m^-2 nm^-1,
  averaged over 10 nm bins [360, 370), [370, 380), ... [830, 840) (the binned values of
  E. Bruneton's precomputed_atmospheric_scattering demo, atmosphere/demo/demo.cc, kSolarIrradiance;
  original data http://rredc.nrel.gov/solar/spectra/am1.5/ASTMG173/ASTMG173.html). We place each bin
  mean at its bin centre (365, 375, ... nm) and interpolate linearly.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import TYPE_CHECKING, TypeVar

import torch

from forward.types import Float, Tensor

if TYPE_CHECKING:
    import numpy as np

_RGB = TypeVar("_RGB", torch.Tensor, "np.ndarray")  # luminance keeps the array type
#: wavelengths (nm): a number, a sequence or a tensor of any shape (flattened to (L,))
WavelengthsLike = float | Sequence[float] | Float[Tensor, "..."]

# (wavelength nm, xbar, ybar, zbar), CIE 1931 2-deg, CVRL ciexyz31.txt, 360..830 nm every 5 nm.
CIE1931_2DEG_5NM: tuple[tuple[float, float, float, float], ...] = (
    (360, 0.0001299, 0.000003917, 0.0006061), (365, 0.0002321, 0.000006965, 0.001086),
    (370, 0.0004149, 0.00001239, 0.001946), (375, 0.0007416, 0.00002202, 0.003486),
    (380, 0.001368, 0.000039, 0.006450001), (385, 0.002236, 0.000064, 0.01054999),
    (390, 0.004243, 0.00012, 0.02005001), (395, 0.00765, 0.000217, 0.03621),
    (400, 0.01431, 0.000396, 0.06785001), (405, 0.02319, 0.00064, 0.1102),
    (410, 0.04351, 0.00121, 0.2074), (415, 0.07763, 0.00218, 0.3713),
    (420, 0.13438, 0.004, 0.6456), (425, 0.21477, 0.0073, 1.0390501),
    (430, 0.2839, 0.0116, 1.3856), (435, 0.3285, 0.01684, 1.62296),
    (440, 0.34828, 0.023, 1.74706), (445, 0.34806, 0.0298, 1.7826),
    (450, 0.3362, 0.038, 1.77211), (455, 0.3187, 0.048, 1.7441),
    (460, 0.2908, 0.06, 1.6692), (465, 0.2511, 0.0739, 1.5281),
    (470, 0.19536, 0.09098, 1.28764), (475, 0.1421, 0.1126, 1.0419),
    (480, 0.09564, 0.13902, 0.8129501), (485, 0.05795001, 0.1693, 0.6162),
    (490, 0.03201, 0.20802, 0.46518), (495, 0.0147, 0.2586, 0.3533),
    (500, 0.0049, 0.323, 0.272), (505, 0.0024, 0.4073, 0.2123),
    (510, 0.0093, 0.503, 0.1582), (515, 0.0291, 0.6082, 0.1117),
    (520, 0.06327, 0.71, 0.07824999), (525, 0.1096, 0.7932, 0.05725001),
    (530, 0.1655, 0.862, 0.04216), (535, 0.2257499, 0.9148501, 0.02984),
    (540, 0.2904, 0.954, 0.0203), (545, 0.3597, 0.9803, 0.0134),
    (550, 0.4334499, 0.9949501, 0.008749999), (555, 0.5120501, 1.0, 0.005749999),
    (560, 0.5945, 0.995, 0.0039), (565, 0.6784, 0.9786, 0.002749999),
    (570, 0.7621, 0.952, 0.0021), (575, 0.8425, 0.9154, 0.0018),
    (580, 0.9163, 0.87, 0.001650001), (585, 0.9786, 0.8163, 0.0014),
    (590, 1.0263, 0.757, 0.0011), (595, 1.0567, 0.6949, 0.001),
    (600, 1.0622, 0.631, 0.0008), (605, 1.0456, 0.5668, 0.0006),
    (610, 1.0026, 0.503, 0.00034), (615, 0.9384, 0.4412, 0.00024),
    (620, 0.8544499, 0.381, 0.00019), (625, 0.7514, 0.321, 0.0001),
    (630, 0.6424, 0.265, 0.00004999999), (635, 0.5419, 0.217, 0.00003),
    (640, 0.4479, 0.175, 0.00002), (645, 0.3608, 0.1382, 0.00001),
    (650, 0.2835, 0.107, 0.0), (655, 0.2187, 0.0816, 0.0),
    (660, 0.1649, 0.061, 0.0), (665, 0.1212, 0.04458, 0.0),
    (670, 0.0874, 0.032, 0.0), (675, 0.0636, 0.0232, 0.0),
    (680, 0.04677, 0.017, 0.0), (685, 0.0329, 0.01192, 0.0),
    (690, 0.0227, 0.00821, 0.0), (695, 0.01584, 0.005723, 0.0),
    (700, 0.01135916, 0.004102, 0.0), (705, 0.008110916, 0.002929, 0.0),
    (710, 0.005790346, 0.002091, 0.0), (715, 0.004109457, 0.001484, 0.0),
    (720, 0.002899327, 0.001047, 0.0), (725, 0.00204919, 0.00074, 0.0),
    (730, 0.001439971, 0.00052, 0.0), (735, 0.0009999493, 0.0003611, 0.0),
    (740, 0.0006900786, 0.0002492, 0.0), (745, 0.0004760213, 0.0001719, 0.0),
    (750, 0.0003323011, 0.00012, 0.0), (755, 0.0002348261, 0.0000848, 0.0),
    (760, 0.0001661505, 0.00006, 0.0), (765, 0.000117413, 0.0000424, 0.0),
    (770, 0.00008307527, 0.00003, 0.0), (775, 0.00005870652, 0.0000212, 0.0),
    (780, 0.00004150994, 0.00001499, 0.0), (785, 0.00002935326, 0.0000106, 0.0),
    (790, 0.00002067383, 0.0000074657, 0.0), (795, 0.00001455977, 0.0000052578, 0.0),
    (800, 0.00001025398, 0.0000037029, 0.0), (805, 0.000007221456, 0.0000026078, 0.0),
    (810, 0.000005085868, 0.0000018366, 0.0), (815, 0.000003581652, 0.0000012934, 0.0),
    (820, 0.000002522525, 0.00000091093, 0.0), (825, 0.000001776509, 0.00000064153, 0.0),
    (830, 0.000001251141, 0.00000045181, 0.0),
)

# IEC 61966-2-1:1999, XYZ (D65) -> linear sRGB.
XYZ_TO_LINEAR_SRGB: tuple[tuple[float, float, float], ...] = (
    (3.2406, -1.5372, -0.4986),
    (-0.9689, 1.8758, 0.0415),
    (0.0557, -0.2040, 1.0570),
)

# ASTM G-173 ETR, W m^-2 nm^-1, mean over [360 + 10 i, 370 + 10 i) nm, i = 0..47 (Bruneton's binning).
SOLAR_IRRADIANCE_TOA_10NM: tuple[float, ...] = (
    1.11776, 1.14259, 1.01249, 1.14716, 1.72765, 1.73054, 1.6887, 1.61253,
    1.91198, 2.03474, 2.02042, 2.02212, 1.93377, 1.95809, 1.91686, 1.8298,
    1.8685, 1.8931, 1.85149, 1.8504, 1.8341, 1.8345, 1.8147, 1.78158, 1.7533,
    1.6965, 1.68194, 1.64654, 1.6048, 1.52143, 1.55622, 1.5113, 1.474, 1.4482,
    1.41018, 1.36775, 1.34188, 1.31429, 1.28303, 1.26758, 1.2367, 1.2082,
    1.18737, 1.14683, 1.12362, 1.1058, 1.07124, 1.04992,
)
SOLAR_TABLE_START_NM = 360.0
SOLAR_TABLE_STEP_NM = 10.0

#: visible range over which colours are integrated (the CMFs are < 1e-4 of their peak outside).
VISIBLE_RANGE_NM = (380.0, 780.0)
#: luminous efficacy at 555 nm, lm/W (CIE); only used to state the unit in lux.
MAX_LUMINOUS_EFFICACY = 683.0


def _tensor(x, dtype=None, device=None) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype or torch.get_default_dtype(), device=device)


def interp1d(x: Float[Tensor, " m"], xp: Float[Tensor, " n"], fp: Float[Tensor, " n *rest"], left: float | None = None,
             right: float | None = None) -> Float[Tensor, " m *rest"]:
    """Linear interpolation of ``fp`` (n, ...) given at increasing ``xp`` (n,) at points ``x`` (m,).

    Outside ``[xp[0], xp[-1]]`` the result is ``left`` / ``right`` (default: the end values)."""
    idx = torch.searchsorted(xp, x.clamp(xp[0], xp[-1]).contiguous()).clamp(1, xp.shape[0] - 1)
    x0, x1 = xp[idx - 1], xp[idx]
    w = ((x - x0) / (x1 - x0)).clamp(0.0, 1.0)
    shape = (-1,) + (1,) * (fp.dim() - 1)
    out = fp[idx - 1] * (1 - w).reshape(shape) + fp[idx] * w.reshape(shape)
    if left is not None:
        out = torch.where((x < xp[0]).reshape(shape), torch.full_like(out, left), out)
    if right is not None:
        out = torch.where((x > xp[-1]).reshape(shape), torch.full_like(out, right), out)
    return out


def cie_cmf(wavelengths_nm: WavelengthsLike, dtype=None, device=None) -> Float[Tensor, "L 3"]:
    """CIE 1931 2-degree (xbar, ybar, zbar) at the given wavelengths (nm), shape (L, 3); table
    interpolated linearly, 0 outside 360..830 nm."""
    lam = _tensor(wavelengths_nm, dtype, device).reshape(-1)
    table = torch.tensor(CIE1931_2DEG_5NM, dtype=lam.dtype, device=lam.device)
    return interp1d(lam, table[:, 0].contiguous(), table[:, 1:], left=0.0, right=0.0)


def _piecewise_gaussian(lam: torch.Tensor, mu: float, s1: float, s2: float) -> torch.Tensor:
    s = torch.where(lam < mu, torch.full_like(lam, s1), torch.full_like(lam, s2))
    return torch.exp(-0.5 * ((lam - mu) / s) ** 2)


def cie_cmf_wyman(wavelengths_nm: WavelengthsLike, dtype=None, device=None) -> Float[Tensor, "L 3"]:
    """Wyman, Sloan & Shirley (JCGT 2013) multi-lobe fit of the CIE 1931 2-degree CMFs, (L, 3)."""
    lam = _tensor(wavelengths_nm, dtype, device).reshape(-1)
    g = _piecewise_gaussian
    x = 1.056 * g(lam, 599.8, 37.9, 31.0) + 0.362 * g(lam, 442.0, 16.0, 26.7) - 0.065 * g(lam, 501.1, 20.4, 26.2)
    y = 0.821 * g(lam, 568.8, 46.9, 40.5) + 0.286 * g(lam, 530.9, 16.3, 31.1)
    z = 1.217 * g(lam, 437.0, 11.8, 36.0) + 0.681 * g(lam, 459.0, 26.0, 13.8)
    return torch.stack((x, y, z), -1)


def cmf_fit_error() -> Float[Tensor, "3"]:
    """Max |WSS fit - table| per function on the 5 nm nodes 380..780 nm, (3,) (float64)."""
    lam = torch.arange(380.0, 780.5, 5.0, dtype=torch.float64)
    return (cie_cmf_wyman(lam) - cie_cmf(lam, dtype=torch.float64)).abs().amax(0)


def solar_irradiance_toa(wavelengths_nm: WavelengthsLike, dtype=None, device=None) -> Float[Tensor, " L"]:
    """Extraterrestrial solar spectral irradiance (ASTM G-173 ETR, 10 nm bin means placed at bin
    centres, linear interpolation, end values held constant), W m^-2 nm^-1, shape (L,)."""
    lam = _tensor(wavelengths_nm, dtype, device).reshape(-1)
    n = len(SOLAR_IRRADIANCE_TOA_10NM)
    centres = SOLAR_TABLE_START_NM + SOLAR_TABLE_STEP_NM * (torch.arange(n, dtype=lam.dtype, device=lam.device) + 0.5)
    values = torch.tensor(SOLAR_IRRADIANCE_TOA_10NM, dtype=lam.dtype, device=lam.device)
    return interp1d(lam, centres, values)


def xyz_to_linear_srgb_matrix(dtype=None, device=None) -> Float[Tensor, "3 3"]:
    """The IEC 61966-2-1 matrix M with rgb = M @ xyz, (3, 3)."""
    return _tensor(XYZ_TO_LINEAR_SRGB, dtype, device)


def xyz_to_rgb(xyz: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3"]:
    """Linear sRGB from CIE XYZ, (..., 3) -> (..., 3)."""
    return xyz @ xyz_to_linear_srgb_matrix(xyz.dtype, xyz.device).T


def rgb_to_xyz(rgb: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3"]:
    """CIE XYZ from linear sRGB, (..., 3) -> (..., 3)."""
    return rgb @ torch.linalg.inv(xyz_to_linear_srgb_matrix(rgb.dtype, rgb.device)).T


def luminance(rgb: _RGB) -> _RGB:
    """CIE Y of linear sRGB (..., 3) -> (...) (Rec. 709 / sRGB primaries, D65). The project's one
    luminance: it takes numpy arrays as well as tensors (only indexing and products are used)."""
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def desaturate_to_gamut(rgb: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 3"]:
    """Bring linear sRGB (..., 3) with a negative channel (spectral colours outside the sRGB gamut,
    e.g. the deep-red sun at the horizon) into the gamut by mixing it with the grey of the same
    luminance just enough that the lowest channel becomes 0; luminance is kept, in-gamut colours are
    untouched, non-positive luminance gives 0. Returns (..., 3). Differentiable (piecewise smooth)."""
    y = luminance(rgb)[..., None]
    m = rgb.min(-1, keepdim=True).values
    bad = m < 0
    pos = y > 0
    k = torch.where(bad & pos, y / torch.where(bad & pos, y - m, torch.ones_like(y)), torch.ones_like(y))
    out = y + k * (rgb - y)
    return torch.where(pos, out, torch.zeros_like(out))


def _fine_grid(dtype, device, step_nm: float = 1.0) -> torch.Tensor:
    lo, hi = VISIBLE_RANGE_NM
    n = int(round((hi - lo) / step_nm))
    return lo + step_nm * (torch.arange(n, dtype=dtype, device=device) + 0.5)  # midpoints


@functools.lru_cache(maxsize=None)
def sun_toa_y_integral(dtype=torch.float64, device=None) -> float:
    """``integral E_toa(lambda) ybar(lambda) d lambda`` over 380..780 nm (W m^-2), 1 nm midpoint rule."""
    lam = _fine_grid(dtype, device)
    return float((solar_irradiance_toa(lam, dtype, device) * cie_cmf(lam, dtype, device)[:, 1]).sum() * 1.0)


#: illuminance of the TOA sun (lux) that one unit of Y stands for.
SUN_TOA_ILLUMINANCE_LUX = MAX_LUMINOUS_EFFICACY * sun_toa_y_integral()


def spectrum_to_xyz(spectrum: Float[Tensor, "*batch L"], wavelengths_nm: WavelengthsLike,
                    cmf: str = "table") -> Float[Tensor, "*batch 3"]:
    """CIE XYZ of spectra (..., L) sampled at ``wavelengths_nm`` (L,) in W m^-2 [sr^-1] nm^-1,
    trapezoid rule over the samples, in units where the TOA sun has Y = 1. Returns (..., 3)."""
    lam = _tensor(wavelengths_nm, spectrum.dtype, spectrum.device).reshape(-1)
    if lam.shape[0] != spectrum.shape[-1]:
        raise ValueError(f"spectrum has {spectrum.shape[-1]} samples but {lam.shape[0]} wavelengths were given")
    fn = cie_cmf if cmf == "table" else cie_cmf_wyman
    c = fn(lam, spectrum.dtype, spectrum.device)  # (L, 3)
    if lam.shape[0] == 1:
        w = torch.ones_like(lam)
    else:
        d = lam[1:] - lam[:-1]
        w = torch.zeros_like(lam)
        w[:-1] += 0.5 * d
        w[1:] += 0.5 * d
    return (spectrum[..., None] * (c * w[:, None])).sum(-2) / sun_toa_y_integral()


def spectrum_to_rgb(spectrum: Float[Tensor, "*batch L"], wavelengths_nm: WavelengthsLike,
                    cmf: str = "table") -> Float[Tensor, "*batch 3"]:
    """Linear sRGB (..., 3) of spectra (..., L) at ``wavelengths_nm`` (L,); see ``spectrum_to_xyz``
    for the normalisation (TOA sun luminance Y = 1)."""
    return xyz_to_rgb(spectrum_to_xyz(spectrum, wavelengths_nm, cmf))


def band_edges(num_bands: int, dtype=None, device=None) -> Float[Tensor, " num_edges"]:
    """``num_bands + 1`` equally spaced band edges over ``VISIBLE_RANGE_NM`` (nm), (num_bands + 1,)."""
    lo, hi = VISIBLE_RANGE_NM
    return torch.linspace(lo, hi, num_bands + 1, dtype=dtype or torch.get_default_dtype(), device=device)


def solar_band_rgb_weights(num_bands: int, dtype=None, device=None, cmf: str = "table",
                           step_nm: float = 1.0) -> Float[Tensor, "num_bands 3"]:
    """RGB response of the TOA sun's light in each of ``num_bands`` equal bands, (num_bands, 3).

    ``W[i] = k M integral_{band i} E_toa(lambda) cmf(lambda) d lambda`` (1 nm midpoint sub-steps,
    k = 1 / Y_sun_toa), so a spectral factor ``f_i`` (transmittance, scattering per unit solar
    irradiance...) that is constant across each band has RGB ``sum_i f_i W[i]``, and
    ``W.sum(0) == sun_rgb_toa()``. Integrating the solar spectrum and the CMFs finely inside each
    band is what lets a few bands reproduce colours (see docs/sky.md)."""
    dtype = dtype or torch.get_default_dtype()
    lam = _fine_grid(torch.float64, None, step_nm)
    fn = cie_cmf if cmf == "table" else cie_cmf_wyman
    integrand = solar_irradiance_toa(lam, torch.float64)[:, None] * fn(lam, torch.float64) * step_nm  # (F, 3)
    edges = band_edges(num_bands, torch.float64)
    band = torch.bucketize(lam, edges[1:-1].contiguous(), right=True)  # 0..num_bands-1
    xyz = torch.zeros(num_bands, 3, dtype=torch.float64).index_add_(0, band, integrand) / sun_toa_y_integral()
    return xyz_to_rgb(xyz).to(dtype=dtype, device=device)


def node_wavelengths(num_nodes: int, dtype=None, device=None) -> Float[Tensor, " num_nodes"]:
    """``num_nodes`` equally spaced wavelengths from 380 to 780 nm inclusive (nm), (num_nodes,)."""
    lo, hi = VISIBLE_RANGE_NM
    return torch.linspace(lo, hi, num_nodes, dtype=dtype or torch.get_default_dtype(), device=device)


def _hat_matrix(num_nodes: int, lam: torch.Tensor) -> torch.Tensor:
    """(F, num_nodes) piecewise-linear 'hat' basis functions on the nodes, evaluated at ``lam``."""
    nodes = node_wavelengths(num_nodes, lam.dtype, lam.device)
    if num_nodes == 1:
        return torch.ones(lam.shape[0], 1, dtype=lam.dtype, device=lam.device)
    h = nodes[1] - nodes[0]
    return (1.0 - (lam[:, None] - nodes[None, :]).abs() / h).clamp(min=0.0)


def solar_node_rgb_weights(num_nodes: int, dtype=None, device=None, cmf: str = "table",
                           step_nm: float = 1.0) -> Float[Tensor, "num_nodes 3"]:
    """RGB weights (num_nodes, 3) for a spectral factor sampled at ``node_wavelengths(num_nodes)``
    and reconstructed piecewise linearly in between: ``W[i] = k M integral hat_i(lambda) E_toa(lambda)
    cmf(lambda) d lambda``. A factor f(lambda) then has RGB ``sum_i f(lambda_i) W[i]`` with a
    second-order (O(h^2)) error, and ``W.sum(0) == sun_rgb_toa()``."""
    dtype = dtype or torch.get_default_dtype()
    lam = _fine_grid(torch.float64, None, step_nm)
    fn = cie_cmf if cmf == "table" else cie_cmf_wyman
    integrand = solar_irradiance_toa(lam, torch.float64)[:, None] * fn(lam, torch.float64) * step_nm  # (F, 3)
    xyz = _hat_matrix(num_nodes, lam).T @ integrand / sun_toa_y_integral()
    return xyz_to_rgb(xyz).to(dtype=dtype, device=device)


def solar_node_irradiance(num_nodes: int, dtype=None, device=None, step_nm: float = 1.0) -> Float[Tensor, " num_nodes"]:
    """Hat-weighted mean TOA solar spectral irradiance at each node, W m^-2 nm^-1, (num_nodes,)."""
    lam = _fine_grid(torch.float64, None, step_nm)
    hat = _hat_matrix(num_nodes, lam)
    e = solar_irradiance_toa(lam, torch.float64)
    return ((hat.T @ e) / hat.sum(0)).to(dtype=dtype or torch.get_default_dtype(), device=device)


def solar_band_centroids(num_bands: int, dtype=None, device=None, step_nm: float = 1.0) -> Float[Tensor, " num_bands"]:
    """Centroid wavelength of each band weighted by the TOA sun's visible power there,
    ``integral lambda E_toa (xbar + ybar + zbar) / integral E_toa (xbar + ybar + zbar)`` (nm), (num_bands,).
    Evaluating a band's spectral factor at its centroid instead of its centre removes the first-order
    error of the band (midpoint) rule."""
    lam = _fine_grid(torch.float64, None, step_nm)
    w = solar_irradiance_toa(lam, torch.float64) * cie_cmf(lam, torch.float64).sum(-1)
    edges = band_edges(num_bands, torch.float64)
    band = torch.bucketize(lam, edges[1:-1].contiguous(), right=True)
    num = torch.zeros(num_bands, dtype=torch.float64).index_add_(0, band, w * lam)
    den = torch.zeros(num_bands, dtype=torch.float64).index_add_(0, band, w)
    return (num / den).to(dtype=dtype or torch.get_default_dtype(), device=device)


def solar_band_mean_irradiance(num_bands: int, dtype=None, device=None,
                               step_nm: float = 1.0) -> Float[Tensor, " num_bands"]:
    """Mean TOA solar spectral irradiance in each band, W m^-2 nm^-1, (num_bands,)."""
    dtype = dtype or torch.get_default_dtype()
    lam = _fine_grid(torch.float64, None, step_nm)
    e = solar_irradiance_toa(lam, torch.float64)
    edges = band_edges(num_bands, torch.float64)
    band = torch.bucketize(lam, edges[1:-1].contiguous(), right=True)
    s = torch.zeros(num_bands, dtype=torch.float64).index_add_(0, band, e)
    c = torch.zeros(num_bands, dtype=torch.float64).index_add_(0, band, torch.ones_like(e))
    return (s / c).to(dtype=dtype, device=device)


def sun_rgb_toa(dtype=None, device=None, cmf: str = "table") -> Float[Tensor, "3"]:
    """Linear sRGB of the TOA sun (Y = 1 by construction of the units), (3,)."""
    return solar_band_rgb_weights(1, dtype, device, cmf)[0]


def chromaticity_xy(rgb: Float[Tensor, "*batch 3"]) -> Float[Tensor, "*batch 2"]:
    """CIE 1931 (x, y) chromaticity of linear sRGB (..., 3) -> (..., 2)."""
    xyz = rgb_to_xyz(rgb)
    s = xyz.sum(-1, keepdim=True)
    return xyz[..., :2] / torch.where(s.abs() > 0, s, torch.ones_like(s))


__all__ = [
    "CIE1931_2DEG_5NM", "XYZ_TO_LINEAR_SRGB", "SOLAR_IRRADIANCE_TOA_10NM", "VISIBLE_RANGE_NM",
    "SUN_TOA_ILLUMINANCE_LUX", "cie_cmf", "cie_cmf_wyman", "cmf_fit_error", "solar_irradiance_toa",
    "xyz_to_rgb", "rgb_to_xyz", "luminance", "spectrum_to_xyz", "spectrum_to_rgb", "band_edges",
    "solar_band_rgb_weights", "solar_band_mean_irradiance", "sun_rgb_toa", "chromaticity_xy",
    "interp1d", "xyz_to_linear_srgb_matrix", "sun_toa_y_integral", "desaturate_to_gamut",
    "node_wavelengths", "solar_node_rgb_weights", "solar_node_irradiance", "solar_band_centroids",
]

