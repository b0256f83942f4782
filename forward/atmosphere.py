"""Spherical Rayleigh + Mie (+ ozone) atmosphere: sun colour at the cloud, sky radiance in any
direction at any sun elevation (twilight included), ground-reflected light below the horizon, and
aerial perspective (paper eq. 3). Torch only, differentiable w.r.t. the sun direction and the
ground albedo, float32 by default and float64 when the inputs are float64, device-agnostic.

Geometry. The planet is a sphere of radius ``planet_radius_km`` centred below the scene; the cloud
scene's ``z = 0`` is the ground, a scene point ``(x, y, z)`` sits at planet-centred position
``(x, y, R + altitude_offset_km + z)`` and its altitude is ``z + altitude_offset_km`` (plus the
planet's curvature for points far from the scene origin). Directions are unit vectors from the
observer towards the sky point, the sun direction points towards the sun (``forward.lights``).

Spectral units. Everything is computed per unit *TOA solar spectral irradiance* in
``num_wavelengths`` (16) equal bands over 380..780 nm (a band's value is evaluated at its
sun-weighted centroid wavelength, ``spectral_scheme``) and turned into linear sRGB with
``forward.colour.solar_band_rgb_weights`` (the solar spectrum and the CMFs are integrated at 1 nm
inside each band). Linear sRGB outside the gamut (the deep-red low sun) is desaturated towards its
luminance (``forward.colour.desaturate_to_gamut``) in every RGB output. RGB units: **the TOA sun has
luminance Y = 1**, i.e. one unit of Y is 1.33e5 lux (``forward.colour.SUN_TOA_ILLUMINANCE_LUX``) and
the TOA sun's RGB is ``forward.colour.sun_rgb_toa()`` = (1.097, 0.977, 0.939). Radiances are these
units per sr. The ``spectral=True`` outputs are absolute, W m^-2 [sr^-1] nm^-1 (factor x band-mean
TOA irradiance).

Radiative transfer (see docs/sky.md for the derivation, numbers and limits):

* transmittance: optical depth = sum over species of (column density) x (coefficient); columns to the
  top of the atmosphere are tabulated once per atmosphere in a (radius, view-zenith) LUT with
  Bruneton & Neyret's (2008) parametrisation, integrated by Simpson's rule;
* single scattering in the air: numerical integration along the view ray (quadratic sample spacing),
  sun transmittance from the LUT, planet shadow as the visible fraction of the sun's disc (a smooth
  step over the disc's angular size, so gradients stay finite at the terminator), Rayleigh and Mie
  (Cornette-Shanks) phase functions at the exact angle;
* multiple scattering in the air: Hillaire (2020, "A Scalable and Production Ready Sky and
  Atmosphere Rendering Technique", EGSR) isotropic approximation: a (altitude, sun-zenith) LUT of
  ``Psi_ms = L_2nd / (1 - f_ms)`` (second order with isotropic phase, summed as a geometric series
  of the transfer factor f_ms) added at every sample as ``sigma_s(x) Psi_ms``; it keeps twilight
  skies non-black. Because Psi is linear in the ground albedo we store its air and ground parts
  separately, so the albedo stays differentiable;
* the ground (Lambertian, spectral albedo): ``albedo / pi x (E_sun mu_s T_sun V + E_sky(mu_s))``
  with ``E_sky`` the sky irradiance at the ground (a mu_s LUT from a hemisphere quadrature of the
  sky above, single + multiple scattering), attenuated by the air to the viewer, plus the air's
  in-scatter on that path.

Constants (every one with its source; defaults are Bruneton's 2017 reference atmosphere, which
Hillaire 2020 uses too; field docs below):

=============================  ==================  ===============================================
field                          default             source
=============================  ==================  ===============================================
planet_radius_km               6360                Bruneton & Neyret 2008 (BN08) / Bruneton 2017
top_radius_km                  6420                BN08 / Bruneton 2017
rayleigh_coefficient           1.24062e-3          Bruneton 2017 demo.cc kRayleigh = 1.24062e-6
                                                   m^-1 um^4: beta_R = c lambda_um^-4 km^-1, i.e.
                                                   (5.802, 13.558, 33.10)e-3 km^-1 at 680/550/440
                                                   (BN08 Table: 5.8, 13.5, 33.1 e-6 m^-1)
rayleigh_scale_height_km       8.0                 BN08, Bruneton 2017
mie_extinction_km              4.44e-3             Bruneton 2017: kMieAngstromBeta / H_M =
                                                   5.328e-3 / 1.2 km (Hillaire 2020: 4.40e-3)
mie_angstrom_alpha             0.0                 Bruneton 2017 (kMieAngstromAlpha)
mie_single_scattering_albedo   0.9                 BN08 (beta_e = beta_s / 0.9), Bruneton 2017
mie_scale_height_km            1.2                 BN08, Bruneton 2017
mie_g                          0.8                 Bruneton 2017 / Hillaire 2020 (BN08: 0.76),
                                                   Cornette-Shanks form (as in both)
ozone_column_du                300                 Bruneton 2017 (300 Dobson units)
ozone profile                  tent 10-25-40 km    Bruneton 2017 demo.cc
ozone cross-section            table, m^2          Bruneton 2017 demo.cc kOzoneCrossSection
                                                   (IUP Bremen O3 spectra 2011, 233 K, 10 nm bins)
dobson unit                    2.687e20 m^-2       Bruneton 2017 (Wikipedia "Dobson unit")
sun_angular_radius_rad         0.004675            Bruneton 2017 (kSunAngularRadius)
ground_albedo                  0.1                 Bruneton 2017 (kGroundAlbedo)
solar spectrum                 ASTM G-173 ETR      forward.colour
=============================  ==================  ===============================================
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from forward import colour
from forward.lights import Sun
from forward.phase import phase_function, rayleigh
from forward.safe import safe_sqrt
from forward.types import RGB, Float, Points, Tensor, Vector3

#: a number or a tensor broadcasting against the directions' leading shape (altitudes, distances, km)
Broadcast = float | Float[Tensor, "*#batch"]
#: a direction given as a tensor (..., 3) or as numbers (normalised by the functions that take it)
DirectionLike = Float[Tensor, "*#batch 3"] | Sequence[float]

# Ozone absorption cross-section, m^2, mean over [360 + 10 i, 370 + 10 i) nm (Bruneton 2017 demo.cc,
# from http://www.iup.uni-bremen.de/gruppen/molspec/databases/referencespectra/o3spectra2011/, 233 K).
OZONE_CROSS_SECTION_10NM: tuple[float, ...] = (
    1.18e-27, 2.182e-28, 2.818e-28, 6.636e-28, 1.527e-27, 2.763e-27, 5.52e-27,
    8.451e-27, 1.582e-26, 2.316e-26, 3.669e-26, 4.924e-26, 7.752e-26, 9.016e-26,
    1.48e-25, 1.602e-25, 2.139e-25, 2.755e-25, 3.091e-25, 3.5e-25, 4.266e-25,
    4.672e-25, 4.398e-25, 4.701e-25, 5.019e-25, 4.305e-25, 3.74e-25, 3.215e-25,
    2.662e-25, 2.238e-25, 1.852e-25, 1.473e-25, 1.209e-25, 9.423e-26, 7.455e-26,
    6.566e-26, 5.105e-26, 4.15e-26, 4.228e-26, 3.237e-26, 2.451e-26, 2.801e-26,
    2.534e-26, 1.624e-26, 1.465e-26, 2.078e-26, 1.383e-26, 7.105e-27,
)
DOBSON_UNIT_PER_M2 = 2.687e20  # molecules m^-2 (Bruneton 2017, Wikipedia "Dobson unit")

#: number of wavelength bands, chosen from the spectral study (docs/sky.md, experiments/sky_performance.py):
#: with 16 centroid bands the sunset/twilight sky colours are within 0.7 % (per channel, relative to
#: the luminance) of a 400-band (1 nm) reference, the sun at 2 / 0.5 degrees elevation within 1.5 / 3 %
#: (chromaticity error < 0.003); 32 bands bring everything within 0.8 % at twice the cost.
DEFAULT_NUM_WAVELENGTHS = 16
#: the ground sky-irradiance table covers sun-zenith cosines [IRRADIANCE_MU_MIN, 1] (sun 30 degrees
#: below the horizon: darker than astronomical twilight's end; held constant below)
IRRADIANCE_MU_MIN = -0.5


def _smoothstep01(x: torch.Tensor) -> torch.Tensor:
    s = x.clamp(0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclass(eq=False)
class Atmosphere:
    """A spherical clear-sky atmosphere; all constants in one place (sources in the module doc).

    Lengths in km, coefficients in km^-1. The LUT sizes and sample counts are numerics, not physics.
    Sun-independent tables (transmittance, multiple scattering, ground irradiance) are computed on
    first use and cached per (dtype, device); the constants are plain floats (not differentiated)."""

    #: planet (ground) radius, km
    planet_radius_km: float = 6360.0
    #: radius of the top of the atmosphere, km
    top_radius_km: float = 6420.0
    #: altitude above the ground sphere of the scene's z = 0, km (the scene's z = 0 is the ground)
    altitude_offset_km: float = 0.0
    #: Rayleigh scattering at sea level: beta_R(lambda) = c * (lambda / 1 um)^-4 km^-1
    rayleigh_coefficient: float = 1.24062e-3
    #: Rayleigh density scale height, km
    rayleigh_scale_height_km: float = 8.0
    #: Mie (aerosol) extinction at sea level at 550 nm, km^-1
    mie_extinction_km: float = 4.44e-3
    #: Angstrom exponent: beta_M(lambda) = beta_M(550) (lambda / 550 nm)^-alpha
    mie_angstrom_alpha: float = 0.0
    #: Mie single-scattering albedo (scattering / extinction)
    mie_single_scattering_albedo: float = 0.9
    #: Mie density scale height, km
    mie_scale_height_km: float = 1.2
    #: Mie phase asymmetry parameter (of ``mie_phase_model``)
    mie_g: float = 0.8
    #: Mie phase function, one of forward.phase.PHASE_MODELS
    mie_phase_model: str = "cornette_shanks"
    #: include ozone absorption
    ozone: bool = True
    #: total ozone column, Dobson units
    ozone_column_du: float = 300.0
    #: ozone tent profile: peak altitude and half width (density 0 at peak +- half width), km
    ozone_peak_altitude_km: float = 25.0
    ozone_half_width_km: float = 15.0
    #: angular radius of the sun's disc, rad (sets the width of the planet-shadow terminator)
    sun_angular_radius_rad: float = 0.004675
    #: default Lambertian ground albedo (scalar; a spectral (L,) tensor may be passed to the methods)
    ground_albedo: float = 0.1
    #: number of wavelengths over 380..780 nm
    num_wavelengths: int = DEFAULT_NUM_WAVELENGTHS
    #: how the L samples stand for the spectrum (docs/sky.md, spectral study): "centroid" (default):
    #: L equal bands over 380..780 nm, each evaluated at its centroid wavelength weighted by the TOA
    #: sun's power through the CMFs, RGB weights from the sun x CMFs integrated at 1 nm over the band;
    #: "band": the same bands evaluated at their centres; "linear": nodes 380..780 nm inclusive with a
    #: piecewise-linear spectrum in between (worse at sunset: exp(-tau) is strongly convex in lambda)
    spectral_scheme: str = "centroid"
    #: samples along a view ray for the in-scatter integral
    view_samples: int = 48
    #: include Hillaire's multiple-scattering term
    multiple_scattering: bool = True
    #: transmittance LUT (radius, view-zenith) resolution and Simpson intervals per LUT ray; the
    #: direct ("exact") column integrals (sun irradiance, transmittance_to_space) use 256 intervals
    transmittance_lut_size: tuple[int, int] = (64, 256)
    transmittance_steps: int = 128
    #: multiple-scattering LUT (altitude, sun-zenith) resolution, directions and samples per direction
    #: (altitude nodes are spaced quadratically: dense near the ground)
    ms_lut_size: tuple[int, int] = (16, 48)
    ms_directions: int = 64
    ms_samples: int = 20
    #: ground sky-irradiance LUT size over sun-zenith cosine [-0.5, 1] and its hemisphere quadrature
    #: (Gauss-Legendre cos-zenith nodes, azimuths over half a circle), samples per ray
    irradiance_lut_size: int = 64
    irradiance_quadrature: tuple[int, int] = (8, 16)
    irradiance_samples: int = 32
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # ------------------------------------------------------------------ constants and spectra
    @property
    def atmosphere_height_km(self) -> float:
        return self.top_radius_km - self.planet_radius_km

    def _key(self, name: str, dtype, device) -> tuple:
        sig = tuple(getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "_cache")
        return (name, dtype, str(device), sig)

    def _cached(self, name, dtype, device, fn):
        key = self._key(name, dtype, device)
        if key not in self._cache:
            with torch.no_grad():
                self._cache[key] = fn()
        return self._cache[key]

    def wavelengths(self, dtype=None, device=None) -> Float[Tensor, " L"]:
        """The sample wavelengths (nm), (L,): nodes (``linear`` scheme) or band centres (``band``)."""
        if self.spectral_scheme == "linear":
            return colour.node_wavelengths(self.num_wavelengths, dtype, device)
        if self.spectral_scheme not in ("band", "centroid"):
            raise ValueError(f"spectral_scheme must be 'linear' or 'band', got {self.spectral_scheme!r}")
        if self.spectral_scheme == "centroid":
            return colour.solar_band_centroids(self.num_wavelengths, dtype, device)
        e = colour.band_edges(self.num_wavelengths, torch.float64)
        return (0.5 * (e[1:] + e[:-1])).to(dtype=dtype or torch.get_default_dtype(), device=device)

    def rayleigh_scattering(self, wavelengths_nm: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
        """Sea-level Rayleigh scattering coefficient, km^-1, at wavelengths (nm) of any shape."""
        return self.rayleigh_coefficient * (wavelengths_nm / 1000.0) ** -4

    def mie_extinction(self, wavelengths_nm: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
        """Sea-level Mie extinction coefficient, km^-1, at wavelengths (nm) of any shape."""
        return self.mie_extinction_km * (wavelengths_nm / 550.0) ** -self.mie_angstrom_alpha

    def mie_scattering(self, wavelengths_nm: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
        """Sea-level Mie scattering coefficient, km^-1, at wavelengths (nm) of any shape."""
        return self.mie_single_scattering_albedo * self.mie_extinction(wavelengths_nm)

    def ozone_absorption(self, wavelengths_nm: Float[Tensor, " L"]) -> Float[Tensor, " L"]:
        """Ozone absorption coefficient at the profile's peak, km^-1 (0 when ozone is off), at
        wavelengths (L,) nm."""
        if not self.ozone:
            return torch.zeros_like(wavelengths_nm)
        n = len(OZONE_CROSS_SECTION_10NM)
        centres = colour.SOLAR_TABLE_START_NM + 10.0 * (torch.arange(n, dtype=wavelengths_nm.dtype,
                                                                     device=wavelengths_nm.device) + 0.5)
        sigma = colour.interp1d(wavelengths_nm, centres,
                                torch.tensor(OZONE_CROSS_SECTION_10NM, dtype=wavelengths_nm.dtype,
                                             device=wavelengths_nm.device))
        # peak number density so that the tent profile (integral = half width) holds the column, m^-3
        n_max = self.ozone_column_du * DOBSON_UNIT_PER_M2 / (self.ozone_half_width_km * 1000.0)
        return sigma * n_max * 1000.0  # m^-1 -> km^-1

    def _coefficients(self, dtype, device) -> dict:
        def build():
            lam = self.wavelengths(torch.float64)
            c = {
                "rayleigh": self.rayleigh_scattering(lam),
                "mie_s": self.mie_scattering(lam),
                "mie_e": self.mie_extinction(lam),
                "ozone": self.ozone_absorption(lam),
                "weights": (colour.solar_node_rgb_weights if self.spectral_scheme == "linear"
                            else colour.solar_band_rgb_weights)(self.num_wavelengths, torch.float64),
                "solar": (colour.solar_node_irradiance if self.spectral_scheme == "linear"
                          else colour.solar_band_mean_irradiance)(self.num_wavelengths, torch.float64),
            }
            c["extinction"] = torch.stack((c["rayleigh"], c["mie_e"], c["ozone"]), 0)  # (3, L)
            c["scattering"] = torch.stack((c["rayleigh"], c["mie_s"], torch.zeros_like(lam)), 0)  # (3, L)
            return {k: v.to(dtype=dtype, device=device) for k, v in c.items()}

        return self._cached("coefficients", dtype, device, build)

    def to_rgb(self, spectral_factor: Float[Tensor, "*batch L"]) -> Float[Tensor, "*batch 3"]:
        """RGB (..., 3) of a per-unit-TOA-irradiance spectral factor (..., L) (see module doc)."""
        w = self._coefficients(spectral_factor.dtype, spectral_factor.device)["weights"]
        return spectral_factor @ w

    def to_spectral(self, spectral_factor: Float[Tensor, "*batch L"]) -> Float[Tensor, "*batch L"]:
        """Absolute spectrum (W m^-2 [sr^-1] nm^-1) of a per-unit-TOA-irradiance factor (..., L)."""
        return spectral_factor * self._coefficients(spectral_factor.dtype, spectral_factor.device)["solar"]

    def densities(self, altitude_km: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch 3"]:
        """Relative densities (Rayleigh, Mie, ozone) at altitudes (...) km, (..., 3)."""
        h = altitude_km.clamp(min=0.0)
        d_r = torch.exp(-h / self.rayleigh_scale_height_km)
        d_m = torch.exp(-h / self.mie_scale_height_km)
        d_o = (1.0 - (h - self.ozone_peak_altitude_km).abs() / self.ozone_half_width_km).clamp(min=0.0)
        return torch.stack((d_r, d_m, d_o), -1)

    # ------------------------------------------------------------------ geometry helpers
    def _ground_albedo(self, ground_albedo, dtype, device) -> torch.Tensor:
        a = self.ground_albedo if ground_albedo is None else ground_albedo
        a = torch.as_tensor(a, dtype=dtype, device=device)
        if a.dim() == 0:
            return a
        if a.shape == (self.num_wavelengths,):
            return a
        raise ValueError(f"ground_albedo must be a scalar or a spectral ({self.num_wavelengths},) tensor "
                         f"matching num_wavelengths; got shape {tuple(a.shape)}")

    def _distance_to_top(self, c0: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Distance along a ray to the top sphere, given c0 = r0^2 - R^2 and b = r0 mu (= o . d)."""
        R, Rt = self.planet_radius_km, self.top_radius_km
        ct = (Rt * Rt - R * R) - c0  # Rt^2 - r0^2 >= 0 inside the atmosphere
        ct = ct.clamp(min=0.0)
        s = safe_sqrt(b * b + ct)
        pos = b > 0
        den = torch.where(pos, b + s, torch.ones_like(s))
        return torch.where(pos, ct / den, s - b)

    def _distance_to_ground(self, c0: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(hits, distance) of a ray to the ground sphere (distance meaningless where not hit)."""
        disc = b * b - c0
        hits = (b < 0) & (disc > 0)
        s = safe_sqrt(torch.where(hits, disc, torch.ones_like(disc)))
        den = torch.where(hits, s - b, torch.ones_like(s))
        return hits, torch.where(hits, c0.clamp(min=0.0) / den, torch.zeros_like(s))

    def _radius_terms(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """From c = r^2 - R^2 (clamped >= 0): (r, altitude = r - R) computed without cancellation."""
        R = self.planet_radius_km
        c = c.clamp(min=0.0)
        r = torch.sqrt(R * R + c)
        return r, c / (r + R)

    def sun_visibility(self, c: Float[Tensor, "*batch"], mu_s: Float[Tensor, "*#batch"]) -> Float[Tensor, "*batch"]:
        """Visible fraction of the sun's disc above the planet's horizon at points with c = r^2 - R^2
        (km^2) and sun-zenith cosine mu_s (broadcast shapes): a smooth step of width +- sun radius
        around the horizon."""
        r, _ = self._radius_terms(c)
        rho = safe_sqrt(c.clamp(min=0.0))
        mu_h = -rho / r
        width = self.sun_angular_radius_rad * self.planet_radius_km / r  # d mu per radian at the horizon
        return _smoothstep01(0.5 + 0.5 * (mu_s - mu_h) / width)

    # ------------------------------------------------------------------ transmittance
    def _columns_exact(self, altitude_km: torch.Tensor, mu: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Column densities (Rayleigh, Mie, ozone) in km from altitude with view-zenith cosine mu to
        the top of the atmosphere, ignoring the ground (Simpson's rule), (..., 3)."""
        n = steps or 256
        n += n % 2
        R = self.planet_radius_km
        h0, mu = torch.broadcast_tensors(altitude_km, mu)
        h0 = h0.clamp(0.0, self.atmosphere_height_km)
        c0 = h0 * (2 * R + h0)
        r0 = R + h0
        b = r0 * mu
        d = self._distance_to_top(c0, b)
        k = torch.arange(n + 1, dtype=h0.dtype, device=h0.device)
        t = d[..., None] * (k / n)
        c = c0[..., None] + t * t + 2.0 * b[..., None] * t
        _, h = self._radius_terms(c)
        dens = self.densities(h)  # (..., n+1, 3)
        w = torch.where(k % 2 == 1, 4.0, 2.0).to(h0.dtype)
        w[0] = 1.0
        w[-1] = 1.0
        return (dens * w[:, None]).sum(-2) * (d / (3.0 * n))[..., None]

    def column_densities(self, altitude_km: float | Float[Tensor, "..."], mu: float | Float[Tensor, "..."],
                         steps: int = 256) -> Float[Tensor, "... 3"]:
        """Column densities (Rayleigh, Mie, ozone), km, from the altitude along a ray of zenith cosine
        ``mu`` to the top of the atmosphere (the ground ignored), (..., 3) for the broadcast shape
        (...) of the two. Optical depth of a species = its sea-level (peak, for ozone) coefficient x
        its column; vertically from the ground the Rayleigh column is H_R (1 - exp(-60 km / H_R)) =
        7.9955 km."""
        mu = torch.as_tensor(mu, dtype=torch.get_default_dtype()) if not torch.is_tensor(mu) else mu
        h = torch.as_tensor(altitude_km, dtype=mu.dtype, device=mu.device)
        return self._columns_exact(h, mu, steps)

    def _transmittance_lut(self, dtype, device) -> torch.Tensor:
        """(1, 3, n_r, n_mu) column densities to the top, Bruneton-Neyret parametrisation."""

        def build():
            n_r, n_mu = self.transmittance_lut_size
            R, Rt = self.planet_radius_km, self.top_radius_km
            H = math.sqrt(Rt * Rt - R * R)
            x_r = torch.linspace(0, 1, n_r, dtype=dtype, device=device)
            x_mu = torch.linspace(0, 1, n_mu, dtype=dtype, device=device)
            rho = (H * x_r)[:, None]
            r = torch.sqrt(rho * rho + R * R)
            d_min = Rt - r
            d_max = rho + H
            d = d_min + x_mu[None, :] * (d_max - d_min)
            mu = torch.where(d > 0, (H * H - rho * rho - d * d) / (2.0 * r * d.clamp(min=1e-12)), torch.ones_like(d))
            mu = mu.clamp(-1.0, 1.0)
            h = (rho * rho / (r + R)).expand_as(mu)  # altitude without cancellation
            cols = self._columns_exact(h, mu, self.transmittance_steps)  # (n_r, n_mu, 3)
            return cols.permute(2, 0, 1)[None].contiguous()

        return self._cached("transmittance_lut", dtype, device, build)

    def _columns_lut(self, c: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """Columns (..., 3) to the top from points with c = r^2 - R^2 along directions with zenith
        cosine mu (clamped at the horizon: rays that would hit the ground use the grazing ray)."""
        R, Rt = self.planet_radius_km, self.top_radius_km
        H = math.sqrt(Rt * Rt - R * R)
        c, mu = torch.broadcast_tensors(c, mu)
        shape = c.shape
        c = c.reshape(-1).clamp(0.0, H * H)
        mu = mu.reshape(-1)
        rho = safe_sqrt(c)
        r = torch.sqrt(R * R + c)
        mu = torch.maximum(mu, -rho / r).clamp(max=1.0)
        d = self._distance_to_top(c, r * mu)
        d_min = Rt - r
        d_max = rho + H
        x_mu = ((d - d_min) / (d_max - d_min)).clamp(0.0, 1.0)
        x_r = rho / H
        lut = self._transmittance_lut(c.dtype, c.device)
        grid = torch.stack((2 * x_mu - 1, 2 * x_r - 1), -1)[None, None]  # (1, 1, P, 2)
        out = F.grid_sample(lut, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, 0].T.reshape(*shape, 3)

    def transmittance_to_space(self, altitude_km: Broadcast, direction: DirectionLike,
                               spectral: bool = True) -> Float[Tensor, "*batch L"] | Float[Tensor, "*batch 3"]:
        """Spectral transmittance (..., L) from altitude(s) (km) along direction(s) (..., 3) to space;
        0 where the ray hits the ground. With ``spectral=False``: the sun-weighted RGB transmittance
        (..., 3). (...) is the broadcast shape of the altitudes and the directions' leading dims."""
        if not torch.is_tensor(direction):
            direction = torch.as_tensor(direction, dtype=torch.get_default_dtype())
        dtype, device = direction.dtype, direction.device
        h = torch.as_tensor(altitude_km, dtype=dtype, device=device)
        mu = direction[..., 2] / direction.norm(dim=-1)
        h, mu = torch.broadcast_tensors(h, mu)
        co = self._coefficients(dtype, device)
        tau = self._columns_exact(h, mu) @ co["extinction"]
        R = self.planet_radius_km
        hc = h.clamp(min=0.0)
        mu_h = -torch.sqrt(hc * (2 * R + hc)) / (R + hc)
        t = torch.where((mu >= mu_h)[..., None], torch.exp(-tau), torch.zeros_like(tau))
        if spectral:
            return t
        return (self.to_rgb(t) / co["weights"].sum(0)).clamp(0.0, 1.0)

    def sun_irradiance_at(self, altitude_km: Broadcast, sun_direction: DirectionLike,
                          spectral: bool = False) -> Float[Tensor, "*batch 3"] | Float[Tensor, "*batch L"]:
        """Direct solar irradiance (on a plane normal to the beam) at the altitude: TOA spectrum x
        air transmittance x visible fraction of the disc. RGB (..., 3) (units: TOA sun Y = 1), or the
        absolute spectrum (..., L) in W m^-2 nm^-1 with ``spectral=True``."""
        s = sun_direction
        if not torch.is_tensor(s):
            s = torch.as_tensor(s, dtype=torch.get_default_dtype())
        dtype, device = s.dtype, s.device
        s = s / s.norm(dim=-1, keepdim=True)
        h = torch.as_tensor(altitude_km, dtype=dtype, device=device).clamp(0.0, self.atmosphere_height_km)
        mu_s = s[..., 2]
        h, mu_s = torch.broadcast_tensors(h, mu_s)
        co = self._coefficients(dtype, device)
        R = self.planet_radius_km
        c = h * (2 * R + h)
        factor = torch.exp(-(self._columns_exact(h, mu_s) @ co["extinction"])) * self.sun_visibility(c, mu_s)[..., None]
        return self.to_spectral(factor) if spectral else colour.desaturate_to_gamut(self.to_rgb(factor))

    # ------------------------------------------------------------------ the ray march
    def _march(self, origin: torch.Tensor, c0: torch.Tensor, dirs: torch.Tensor, sun: torch.Tensor,
               n: int, max_distance: torch.Tensor | None = None, spacing: str = "quadratic",
               ground: bool = True, ms: tuple | None = None, isotropic: bool = False,
               irradiance: tuple | None = None, albedo: torch.Tensor | None = None) -> dict:
        """In-scatter integrals along rays (P,) from planet-centred ``origin`` (P, 3) with
        ``c0 = |origin|^2 - R^2`` (P,), directions (P, 3), sun (3,) or (P, 3).

        Returns spectral per-unit-TOA-irradiance tensors (P, L): ``rayleigh`` and ``mie`` (phase
        not applied; with ``isotropic`` they hold sigma_s p_u-weighted single scattering summed),
        ``ms_air``/``ms_ground`` (multiple-scattering term, ground part per unit albedo), ``trans``
        (path transmittance), ``transfer`` (integral of sigma_s T, Hillaire's L_f), and ground
        terms when the ray hits it: ``hits`` (P,), ``ground_sun`` (mu T V / pi per unit albedo),
        ``ground_sky0`` / ``ground_sky1`` (E_sky / pi per unit albedo, split into its albedo-free
        and per-albedo parts)."""
        co = self._coefficients(dirs.dtype, dirs.device)
        ext, sca = co["extinction"], co["scattering"]
        b = (origin * dirs).sum(-1)
        t_top = self._distance_to_top(c0, b)
        if ground:
            hits, t_g = self._distance_to_ground(c0, b)
            t_end = torch.where(hits, t_g, t_top)
        else:
            hits = torch.zeros_like(b, dtype=torch.bool)
            t_end = t_top
        if max_distance is not None:
            md = torch.as_tensor(max_distance, dtype=dirs.dtype, device=dirs.device).expand_as(t_end)
            hits = hits & (t_end <= md)
            t_end = torch.minimum(t_end, md.clamp(min=0.0))
        u = (torch.arange(n, dtype=dirs.dtype, device=dirs.device) + 0.5) / n
        if spacing == "quadratic":
            t = t_end[:, None] * u * u
            dt = t_end[:, None] * (2.0 * u / n)
        else:
            t = t_end[:, None] * u
            dt = (t_end / n)[:, None].expand_as(t)
        c = c0[:, None] + t * t + 2.0 * b[:, None] * t  # (P, n)
        r, h = self._radius_terms(c)
        o_s = (origin * sun).sum(-1)
        d_s = (dirs * sun).sum(-1)
        mu_s = ((o_s[:, None] + t * d_s[:, None]) / r).clamp(-1.0, 1.0)
        dens = self.densities(h)  # (P, n, 3)
        col = dens * dt[..., None]
        col_view = torch.cumsum(col, 1) - 0.5 * col  # midpoint: column from the origin to the sample
        col_sun = self._columns_lut(c, mu_s)
        vis = self.sun_visibility(c, mu_s)  # (P, n)
        att_view = torch.exp(-(col_view @ ext))  # (P, n, L)
        att = att_view * torch.exp(-(col_sun @ ext)) * vis[..., None]
        w_r = dens[..., 0:1] * dt[..., None] * sca[0]  # sigma_R dt (P, n, L)
        w_m = dens[..., 1:2] * dt[..., None] * sca[1]
        out = {"hits": hits, "t_end": t_end}
        out["rayleigh"] = (w_r * att).sum(1)
        out["mie"] = (w_m * att).sum(1)
        out["transfer"] = ((w_r + w_m) * att_view).sum(1)
        out["trans"] = torch.exp(-(col.sum(1) @ ext))
        if ms is not None:
            psi_air, psi_gnd = self._ms_lookup(ms, h, mu_s)  # (P, n, L) each
            src = (w_r + w_m) * att_view
            out["ms_air"] = (src * psi_air).sum(1)
            out["ms_ground"] = (src * psi_gnd).sum(1)
        if ground:
            cg = torch.zeros_like(t_end)
            mu_g = ((o_s + t_end * d_s) / self.planet_radius_km).clamp(-1.0, 1.0)
            t_sun_g = torch.exp(-(self._columns_lut(cg, mu_g) @ ext))
            vis_g = self.sun_visibility(cg, mu_g)
            out["ground_sun"] = t_sun_g * (mu_g.clamp(min=0.0) * vis_g / math.pi)[:, None]
            if irradiance is not None:
                e0, e1 = self._irradiance_lookup(irradiance, mu_g)
                out["ground_sky0"] = e0 / math.pi
                out["ground_sky1"] = e1 / math.pi
        return out

    def _march_chunked(self, origin, c0, dirs, sun, n, max_distance=None, budget: int = 1 << 19, **kw) -> dict:
        """``_march`` over chunks of rays so that (rays x samples x wavelengths) stays <= budget."""
        P = dirs.shape[0]
        chunk = max(16, budget // max(1, n * self.num_wavelengths))
        if P <= chunk:
            return self._march(origin, c0, dirs, sun, n, max_distance=max_distance, **kw)
        outs = []
        for a in range(0, P, chunk):
            sl = slice(a, a + chunk)
            s = sun[sl] if sun.dim() == 2 else sun
            md = max_distance[sl] if torch.is_tensor(max_distance) and max_distance.dim() > 0 else max_distance
            outs.append(self._march(origin[sl], c0[sl], dirs[sl], s, n, max_distance=md, **kw))
        return {k: torch.cat([o[k] for o in outs], 0) for k in outs[0]}

    # ------------------------------------------------------------------ multiple scattering LUT
    def _ms_lut(self, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Hillaire 2020 Psi_ms(altitude, mu_s): air part and ground part (per unit albedo), each
        (1, L, n_h, n_mu) for grid_sample (x: mu_s in [-1, 1], y: altitude in [0, top])."""

        def build():
            n_h, n_mu = self.ms_lut_size
            R = self.planet_radius_km
            hs = (self.atmosphere_height_km - 1e-3) * torch.linspace(0.0, 1.0, n_h, dtype=dtype, device=device) ** 2
            mus = _ms_mu_from_x(torch.linspace(-1.0, 1.0, n_mu, dtype=dtype, device=device))
            m = self.ms_directions
            # Fibonacci sphere: equal-area directions, weight 4 pi / m each
            k = torch.arange(m, dtype=dtype, device=device) + 0.5
            z = 1.0 - 2.0 * k / m
            phi = math.pi * (1.0 + 5.0 ** 0.5) * k
            rr = torch.sqrt((1.0 - z * z).clamp(min=0.0))
            dirs = torch.stack((rr * torch.cos(phi), rr * torch.sin(phi), z), -1)  # (m, 3)
            L = self.num_wavelengths
            psi_air = torch.zeros(n_h, n_mu, L, dtype=dtype, device=device)
            psi_gnd = torch.zeros_like(psi_air)
            p_u = 1.0 / (4.0 * math.pi)
            for i in range(n_h):
                h = hs[i]
                sun = torch.stack((torch.sqrt(1 - mus * mus), torch.zeros_like(mus), mus), -1)  # (n_mu, 3)
                P = n_mu * m
                origin = torch.zeros(P, 3, dtype=dtype, device=device)
                origin[:, 2] = R + h
                c0 = (h * (2 * R + h)).expand(P)
                d = dirs.repeat(n_mu, 1)
                s = sun.repeat_interleave(m, 0)
                o = self._march_chunked(origin, c0, d, s, self.ms_samples, ground=True)
                single = (o["rayleigh"] + o["mie"]) * p_u  # isotropic first scattering
                l_air = single.reshape(n_mu, m, L)
                l_gnd = (o["trans"] * o["ground_sun"] * o["hits"][:, None]).reshape(n_mu, m, L)
                f_ms = o["transfer"].reshape(n_mu, m, L).mean(1)  # int p_u L_f dw with weights 4pi/m
                geom = 1.0 / (1.0 - f_ms)
                psi_air[i] = l_air.mean(1) * geom
                psi_gnd[i] = l_gnd.mean(1) * geom
            return (psi_air.permute(2, 0, 1)[None].contiguous(), psi_gnd.permute(2, 0, 1)[None].contiguous())

        return self._cached("ms_lut", dtype, device, build)

    def _ms_lookup(self, ms: tuple, h: torch.Tensor, mu_s: torch.Tensor):
        """Psi (air, ground per unit albedo) at altitudes h and sun cosines mu_s (same shape S): (S, L)."""
        psi_air, psi_gnd = ms
        shape = h.shape
        gx = _ms_x_from_mu(mu_s.reshape(-1))
        gy = 2.0 * torch.sqrt((h.reshape(-1) / (self.atmosphere_height_km - 1e-3)).clamp(0.0, 1.0) + 1e-12) - 1.0
        grid = torch.stack((gx, gy), -1)[None, None]
        both = torch.cat((psi_air, psi_gnd), 1)
        out = F.grid_sample(both, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0].T
        L = psi_air.shape[1]
        return out[:, :L].reshape(*shape, L), out[:, L:].reshape(*shape, L)

    def _ms(self, dtype, device):
        return self._ms_lut(dtype, device) if self.multiple_scattering else None

    # ------------------------------------------------------------------ ground irradiance LUT
    def _irradiance_lut(self, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Sky irradiance on the horizontal ground vs sun-zenith cosine in [-1, 1]: (E0, E1) each
        (n, L), E_sky = E0 + albedo E1 (E1 from the ground part of the multiple scattering)."""

        def build():
            n = self.irradiance_lut_size
            n_t, n_p = self.irradiance_quadrature
            R = self.planet_radius_km
            mus = torch.linspace(IRRADIANCE_MU_MIN, 1.0, n, dtype=dtype, device=device)
            x, w = _gauss_legendre(n_t, dtype, device)  # on [0, 1]: cos zenith of the view
            phi = (torch.arange(n_p, dtype=dtype, device=device) + 0.5) * (math.pi / n_p)  # half circle
            ct = x[:, None].expand(n_t, n_p)
            st = torch.sqrt(1 - ct * ct)
            dirs = torch.stack((st * torch.cos(phi), st * torch.sin(phi), ct), -1).reshape(-1, 3)
            # cos-weighted; the half circle counts twice (the sky is symmetric about the sun's plane)
            wq = (w[:, None] * x[:, None] * (2.0 * math.pi / n_p)).expand(n_t, n_p).reshape(-1)
            Q = dirs.shape[0]
            ms = self._ms(dtype, device)
            sun = torch.stack((torch.sqrt(1 - mus * mus), torch.zeros_like(mus), mus), -1)
            origin = torch.zeros(n * Q, 3, dtype=dtype, device=device)
            origin[:, 2] = R
            c0 = torch.zeros(n * Q, dtype=dtype, device=device)
            d = dirs.repeat(n, 1)
            s = sun.repeat_interleave(Q, 0)
            o = self._march_chunked(origin, c0, d, s, self.irradiance_samples, ground=False, ms=ms)
            nu = (d * s).sum(-1)
            rad0 = rayleigh(nu)[:, None] * o["rayleigh"] + self._mie_phase(nu)[:, None] * o["mie"]
            rad1 = torch.zeros_like(rad0)
            if ms is not None:
                rad0 = rad0 + o["ms_air"]
                rad1 = o["ms_ground"]
            L = rad0.shape[-1]
            e0 = (rad0.reshape(n, Q, L) * wq[None, :, None]).sum(1)
            e1 = (rad1.reshape(n, Q, L) * wq[None, :, None]).sum(1)
            return e0, e1

        return self._cached("irradiance_lut", dtype, device, build)

    def _irradiance_lookup(self, tables: tuple, mu_s: torch.Tensor):
        e0, e1 = tables
        n = e0.shape[0]
        x = (mu_s.clamp(IRRADIANCE_MU_MIN, 1.0) - IRRADIANCE_MU_MIN) / (1.0 - IRRADIANCE_MU_MIN) * (n - 1)
        i0 = x.detach().floor().clamp(0, n - 2).long()
        f = (x - i0.to(x.dtype))[..., None]
        return (e0[i0] * (1 - f) + e0[i0 + 1] * f, e1[i0] * (1 - f) + e1[i0 + 1] * f)

    def _mie_phase(self, nu: torch.Tensor) -> torch.Tensor:
        return phase_function(nu, self.mie_g, self.mie_phase_model, 0.0)

    def precompute(self, dtype=None, device=None) -> Atmosphere:
        """Build the sun-independent tables now (else on first use)."""
        dtype = dtype or torch.get_default_dtype()
        self._transmittance_lut(dtype, device)
        self._ms(dtype, device)
        self._irradiance_lut(dtype, device)
        return self

    # ------------------------------------------------------------------ public radiance functions
    def _sky_components(self, dirs: torch.Tensor, sun: torch.Tensor, altitude_km, albedo, n: int | None = None,
                        budget: int = 1 << 19) -> dict:
        """Phase-free spectral components for directions (P, 3) at the altitude (observer above the
        scene origin): ``rayleigh``, ``mie`` (multiply by the phase functions) and ``iso`` (multiple
        scattering + ground-reflected light, no phase), each (P, L)."""
        dtype, device = dirs.dtype, dirs.device
        R = self.planet_radius_km
        h = torch.as_tensor(altitude_km, dtype=dtype, device=device).clamp(0.0, self.atmosphere_height_km - 1e-3)
        ms = self._ms(dtype, device)
        irr = self._irradiance_lut(dtype, device)
        a = self._ground_albedo(albedo, dtype, device)
        parts: dict[str, list[torch.Tensor]] = {"rayleigh": [], "mie": [], "iso": []}
        n = n or self.view_samples
        chunk = max(16, budget // (n * self.num_wavelengths))
        for start in range(0, dirs.shape[0], chunk):
            d = dirs[start:start + chunk]
            P = d.shape[0]
            origin = torch.zeros(P, 3, dtype=dtype, device=device)
            origin = origin + torch.stack((torch.zeros_like(h), torch.zeros_like(h), R + h))
            c0 = (h * (2 * R + h)).expand(P)
            o = self._march(origin, c0, d, sun, n, ground=True, ms=ms, irradiance=irr)
            iso = torch.zeros_like(o["rayleigh"])
            if ms is not None:
                iso = o["ms_air"] + a * o["ms_ground"]
            ground = a * (o["ground_sun"] + o["ground_sky0"] + a * o["ground_sky1"])
            iso = iso + torch.where(o["hits"][:, None], o["trans"] * ground, torch.zeros_like(ground))
            parts["rayleigh"].append(o["rayleigh"])
            parts["mie"].append(o["mie"])
            parts["iso"].append(iso)
        return {k: torch.cat(v, 0) for k, v in parts.items()}

    def sky_radiance(self, directions: Float[Tensor, "*batch 3"] | Sequence[float], sun_direction: Vector3 | Sequence[float],
                     altitude_km: float | Float[Tensor, ""] = 0.0,
                     ground_albedo: float | Float[Tensor, ""] | Float[Tensor, " L"] | None = None, spectral: bool = False,
                     samples: int | None = None) -> Float[Tensor, "*batch 3"] | Float[Tensor, "*batch L"]:
        """Sky radiance seen from ``altitude_km`` (above the ground) in ``directions`` (..., 3), the sun
        disc itself excluded. Below the horizon: the ground's reflected sun and sky light attenuated
        by the air, plus the air's in-scatter. RGB (..., 3) in TOA-sun-Y = 1 units per sr, or the
        absolute spectrum (..., L) in W m^-2 sr^-1 nm^-1 with ``spectral=True``."""
        dirs, sun = _prepare(directions, sun_direction)
        lead = dirs.shape[:-1]
        flat = dirs.reshape(-1, 3)
        comp = self._sky_components(flat, sun, altitude_km, ground_albedo, samples)
        nu = (flat * sun).sum(-1)
        spec = rayleigh(nu)[:, None] * comp["rayleigh"] + self._mie_phase(nu)[:, None] * comp["mie"] + comp["iso"]
        out = self.to_spectral(spec) if spectral else colour.desaturate_to_gamut(self.to_rgb(spec))
        return out.reshape(*lead, out.shape[-1])

    def aerial_perspective(self, eye_altitude_km: Broadcast, directions: Points, distances_km: Broadcast,
                           sun_direction: Vector3, eye_offset_km: Float[Tensor, "*#batch 2"] | None = None,
                           samples: int = 32, spectral: bool = False,
                           ground_albedo: float | Float[Tensor, ""] | Float[Tensor, " L"] | None = None,
                           ) -> tuple[Float[Tensor, "*batch C"], Float[Tensor, "*batch C"]]:
        """Air between an eye and scene points (paper eq. 3: I = I_cloud G_a + I_inscatter).

        Args:
            eye_altitude_km: eye altitude above the ground, scalar or (...).
            directions: (..., 3) unit view directions (eye -> scene).
            distances_km: (...) path lengths (clamped at the ground / top of the atmosphere).
            sun_direction: (3,) towards the sun.
            eye_offset_km: optional (..., 2) horizontal (x, y) offset of the eye from the scene
                origin (only the planet's curvature makes it matter).
        Returns:
            (transmittance, inscatter): RGB (..., 3) each (C = 3). The transmittance is the sun-spectrum
            weighted mean of the spectral transmittance per channel (clamped to [0, 1]); the
            in-scatter is radiance in TOA-sun-Y = 1 units per sr. With ``spectral=True`` both are
            spectral (..., L) (C = L; transmittance dimensionless, in-scatter in W m^-2 sr^-1 nm^-1).
        """
        dirs, sun = _prepare(directions, sun_direction)
        dtype, device = dirs.dtype, dirs.device
        lead = dirs.shape[:-1]
        R = self.planet_radius_km
        h = torch.as_tensor(eye_altitude_km, dtype=dtype, device=device).clamp(0.0, self.atmosphere_height_km - 1e-3)
        dist = torch.as_tensor(distances_km, dtype=dtype, device=device)
        h = torch.broadcast_to(h, lead).reshape(-1)
        dist = torch.broadcast_to(dist, lead).reshape(-1)
        flat = dirs.reshape(-1, 3)
        if eye_offset_km is not None:
            xy = torch.as_tensor(eye_offset_km, dtype=dtype, device=device).expand(*lead, 2).reshape(-1, 2)
        else:
            xy = torch.zeros(flat.shape[0], 2, dtype=dtype, device=device)
        origin = torch.cat((xy, (R + h)[:, None]), -1)
        c0 = (xy * xy).sum(-1) + h * (2 * R + h)
        ms = self._ms(dtype, device)
        o = self._march_chunked(origin, c0, flat, sun, samples, max_distance=dist, spacing="uniform", ground=True,
                                ms=ms)
        nu = (flat * sun).sum(-1)
        ins = rayleigh(nu)[:, None] * o["rayleigh"] + self._mie_phase(nu)[:, None] * o["mie"]
        if ms is not None:
            ins = ins + o["ms_air"] + self._ground_albedo(ground_albedo, dtype, device) * o["ms_ground"]
        trans = o["trans"]
        if spectral:
            return trans.reshape(*lead, -1), self.to_spectral(ins).reshape(*lead, -1)
        w = self._coefficients(dtype, device)["weights"]
        t_rgb = (trans @ w / w.sum(0)).clamp(0.0, 1.0)
        return t_rgb.reshape(*lead, 3), colour.desaturate_to_gamut(self.to_rgb(ins)).reshape(*lead, 3)


#: the multiple-scattering LUT's sun-zenith nodes are uniform in x in [-1, 1] with
#: mu_s = sinh(k x) / sinh(k), k = 3: 3.3x denser near the horizon than uniform, where Psi falls by orders
#: of magnitude through twilight
MS_MU_STRETCH = 3.0


def _ms_mu_from_x(x: torch.Tensor) -> torch.Tensor:
    return torch.sinh(MS_MU_STRETCH * x) / math.sinh(MS_MU_STRETCH)


def _ms_x_from_mu(mu: torch.Tensor) -> torch.Tensor:
    return torch.asinh(mu.clamp(-1.0, 1.0) * math.sinh(MS_MU_STRETCH)) / MS_MU_STRETCH


def _gauss_legendre(n: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Legendre nodes and weights on [0, 1] (Golub-Welsch, computed in float64)."""
    k = torch.arange(1, n, dtype=torch.float64)
    beta = k / torch.sqrt(4 * k * k - 1)
    J = torch.diag(beta, 1) + torch.diag(beta, -1)
    x, v = torch.linalg.eigh(J)
    w = 2 * v[0] ** 2
    return ((x + 1) / 2).to(dtype=dtype, device=device), (w / 2).to(dtype=dtype, device=device)


def _prepare(directions, sun_direction) -> tuple[torch.Tensor, torch.Tensor]:
    """Tensors with a common float dtype/device; directions and sun normalised."""
    ref = directions if torch.is_tensor(directions) else (sun_direction if torch.is_tensor(sun_direction) else None)
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.get_default_dtype()
    device = ref.device if ref is not None else None
    d = torch.as_tensor(directions, dtype=dtype, device=device)
    s = torch.as_tensor(sun_direction, dtype=dtype, device=device)
    d = d / d.norm(dim=-1, keepdim=True)
    s = s / s.norm()
    return d, s


# ---------------------------------------------------------------------------- precomputed sky
class AtmosphereSky:
    """The sky of one sun direction at one altitude, precomputed into a LUT, with the small protocol
    of ``forward.lights.ConstantSky`` users need: ``radiance(directions) -> (..., 3)`` and
    ``sun_irradiance() -> (3,)``, plus ``aerial_perspective``.

    LUT: ``lut_size = (n_elevation, n_azimuth)`` nodes over elevation (non-linear: dense at the
    horizon, which sits between two rows, at the altitude's horizon dip angle) and azimuth relative to
    the sun's (0..180 degrees; the sky is symmetric about the sun's vertical plane). Each node stores
    the RGB of the phase-free Rayleigh and Mie single-scattering integrals and of the isotropic rest
    (multiple scattering + ground); ``radiance`` interpolates them and applies the Rayleigh and Mie
    phase functions at the exact scattering angle, so the glow around the sun is as sharp as the phase
    function. Everything is differentiable w.r.t. ``sun_direction`` (through the LUT computation and
    the lookup) and ``ground_albedo``."""

    def __init__(self, sun_direction: Vector3 | Sequence[float], altitude_km: float = 0.0,
                 ground_albedo: float | Float[Tensor, ""] | Float[Tensor, " L"] | None = None,
                 atmosphere: Atmosphere | None = None, lut_size: tuple[int, int] = (64, 64),
                 dtype=None, device=None):
        """``sun_direction`` (3,) towards the sun (its dtype/device are the sky's); ``altitude_km``:
        the observer's altitude above the ground (for a cloud: its scene z plus the atmosphere's
        ``altitude_offset_km``); ``ground_albedo``: scalar or spectral (L,), default the
        atmosphere's; ``atmosphere``: default ``default_atmosphere()`` (shared, cached tables)."""
        self.atmosphere = atmosphere if atmosphere is not None else default_atmosphere()
        s = sun_direction if torch.is_tensor(sun_direction) else torch.as_tensor(
            sun_direction, dtype=dtype or torch.get_default_dtype(), device=device)
        if dtype is not None or device is not None:
            s = s.to(dtype=dtype or s.dtype, device=device or s.device)
        self.sun_direction = s / s.norm()
        self.altitude_km = float(altitude_km)
        self.ground_albedo = ground_albedo
        self.lut_size = tuple(lut_size)
        n_el, n_az = self.lut_size
        if n_el % 2 or n_el < 4 or n_az < 2:
            raise ValueError(f"lut_size must be (even n_elevation >= 4, n_azimuth >= 2), got {lut_size}")
        dt, dev = self.sun_direction.dtype, self.sun_direction.device
        R = self.atmosphere.planet_radius_km
        self._horizon = -math.acos(R / (R + max(self.altitude_km, 0.0)))  # elevation of the horizon, rad
        v = torch.linspace(0.0, 1.0, n_el, dtype=dt, device=dev)
        el = self._elevation_from_v(v)
        az = torch.linspace(0.0, math.pi, n_az, dtype=dt, device=dev)
        ce, se = torch.cos(el)[:, None], torch.sin(el)[:, None]
        dirs = torch.stack((ce * torch.cos(az), ce * torch.sin(az), se.expand(n_el, n_az)), -1).reshape(-1, 3)
        s = self.sun_direction
        sun_local = torch.stack((safe_sqrt(s[0] * s[0] + s[1] * s[1]), torch.zeros_like(s[0]), s[2]))
        comp = self.atmosphere._sky_components(dirs, sun_local, self.altitude_km, ground_albedo)
        rgb = torch.cat([self.atmosphere.to_rgb(comp[k]) for k in ("rayleigh", "mie", "iso")], -1)  # (P, 9)
        self.lut = rgb.reshape(n_el, n_az, 9).permute(2, 0, 1)[None].contiguous()  # (1, 9, n_el, n_az)
        self._sun_irradiance = self.atmosphere.sun_irradiance_at(self.altitude_km, self.sun_direction)

    def _elevation_from_v(self, v: torch.Tensor) -> torch.Tensor:
        eh = self._horizon
        up = eh + (math.pi / 2 - eh) * ((v - 0.5) / 0.5).clamp(min=0.0) ** 2
        down = eh - (eh + math.pi / 2) * ((0.5 - v) / 0.5).clamp(min=0.0) ** 2
        return torch.where(v >= 0.5, up, down)

    def _v_from_elevation(self, el: torch.Tensor) -> torch.Tensor:
        eh = self._horizon
        up = 0.5 + 0.5 * safe_sqrt(((el - eh) / (math.pi / 2 - eh)).clamp(min=0.0), eps=0.0)
        down = 0.5 - 0.5 * safe_sqrt(((eh - el) / (eh + math.pi / 2)).clamp(min=0.0), eps=0.0)
        return torch.where(el >= eh, up, down)

    def radiance(self, directions: Points) -> Float[Tensor, "*batch 3"]:
        """Sky radiance RGB (..., 3) in directions (..., 3) (sun disc excluded), interpolated."""
        d = torch.as_tensor(directions, dtype=self.sun_direction.dtype, device=self.sun_direction.device)
        lead = d.shape[:-1]
        d = (d / d.norm(dim=-1, keepdim=True)).reshape(-1, 3)
        s = self.sun_direction
        hxy = safe_sqrt(d[:, 0] ** 2 + d[:, 1] ** 2, eps=0.0)
        el = torch.atan2(d[:, 2], hxy)
        cross = (d[:, 0] * s[1] - d[:, 1] * s[0]).abs()
        dot = d[:, 0] * s[0] + d[:, 1] * s[1]
        degenerate = (cross * cross + dot * dot) < 1e-20
        az = torch.atan2(torch.where(degenerate, torch.zeros_like(cross), cross),
                         torch.where(degenerate, torch.ones_like(dot), dot))
        v = self._v_from_elevation(el)
        u = az / math.pi
        grid = torch.stack((2 * u - 1, 2 * v - 1), -1)[None, None]
        vals = F.grid_sample(self.lut, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, :, 0].T
        nu = (d * s).sum(-1)
        out = (rayleigh(nu)[:, None] * vals[:, 0:3] + self.atmosphere._mie_phase(nu)[:, None] * vals[:, 3:6]
               + vals[:, 6:9])
        return colour.desaturate_to_gamut(out).reshape(*lead, 3)

    def __call__(self, directions: Points) -> Float[Tensor, "*batch 3"]:
        """``radiance(directions)``: the sky as a function (``forward.sky_light.as_radiance_function``)."""
        return self.radiance(directions)

    def sun_irradiance(self) -> RGB:
        """RGB irradiance (3,) of the sun at the sky's altitude (normal to the beam)."""
        return self._sun_irradiance

    def sun(self) -> Sun:
        """A ``forward.lights.Sun`` with this sky's direction and attenuated irradiance."""
        return Sun(direction=self.sun_direction, irradiance=self._sun_irradiance)

    def aerial_perspective(self, eye: Float[Tensor, "*#batch 3"] | Sequence[float], directions: Points, distances_km: Broadcast,
                           samples: int = 32) -> tuple[Float[Tensor, "*batch 3"], Float[Tensor, "*batch 3"]]:
        """(transmittance RGB, in-scatter RGB) (..., 3) for paths from scene position ``eye`` (3,) or
        (..., 3) (km, altitude = z + the atmosphere's ``altitude_offset_km``) along ``directions``
        over ``distances_km``; see ``Atmosphere.aerial_perspective``."""
        e = torch.as_tensor(eye, dtype=self.sun_direction.dtype, device=self.sun_direction.device)
        alt = e[..., 2] + self.atmosphere.altitude_offset_km
        return self.atmosphere.aerial_perspective(alt, directions, distances_km, self.sun_direction,
                                                  eye_offset_km=e[..., :2], samples=samples)


# ---------------------------------------------------------------------------- module-level functions
_DEFAULT: Atmosphere | None = None


def default_atmosphere() -> Atmosphere:
    """A shared ``Atmosphere()`` with the documented defaults (its tables are cached)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Atmosphere()
    return _DEFAULT


def wavelengths(atmosphere: Atmosphere | None = None, dtype=None, device=None) -> Float[Tensor, " L"]:
    """Band-centre wavelengths (nm) of the (default) atmosphere, (L,)."""
    return (atmosphere or default_atmosphere()).wavelengths(dtype, device)


def transmittance_to_space(altitude_km: Broadcast, direction: DirectionLike,
                           atmosphere: Atmosphere | None = None) -> Float[Tensor, "*batch L"]:
    """Spectral transmittance (..., L) from the altitude to space along ``direction`` (..., 3)."""
    return (atmosphere or default_atmosphere()).transmittance_to_space(altitude_km, direction)


def sun_irradiance_at(altitude_km: Broadcast, sun_direction: DirectionLike,
                      atmosphere: Atmosphere | None = None) -> Float[Tensor, "*batch 3"]:
    """RGB direct sun irradiance at the altitude (TOA sun Y = 1 units): (3,) for one altitude and one
    direction (3,), else (..., 3) for their broadcast shape (...)."""
    return (atmosphere or default_atmosphere()).sun_irradiance_at(altitude_km, sun_direction)


def sky_radiance(directions: Float[Tensor, "*batch 3"] | Sequence[float], sun_direction: Vector3 | Sequence[float],
                 altitude_km: float | Float[Tensor, ""] = 0.0,
                 ground_albedo: float | Float[Tensor, ""] | Float[Tensor, " L"] | None = None,
                 atmosphere: Atmosphere | None = None) -> Float[Tensor, "*batch 3"]:
    """RGB (..., 3) sky radiance in ``directions`` (..., 3) at the altitude; see ``Atmosphere.sky_radiance``."""
    return (atmosphere or default_atmosphere()).sky_radiance(directions, sun_direction, altitude_km, ground_albedo)


def aerial_perspective(eye_altitude_km: Broadcast, directions: Points, distances_km: Broadcast, sun_direction: Vector3,
                       atmosphere: Atmosphere | None = None) -> tuple[Float[Tensor, "*batch 3"], Float[Tensor, "*batch 3"]]:
    """(transmittance RGB (..., 3), in-scatter RGB (..., 3)); see ``Atmosphere.aerial_perspective``."""
    return (atmosphere or default_atmosphere()).aerial_perspective(eye_altitude_km, directions, distances_km,
                                                                  sun_direction)


__all__ = [
    "Atmosphere", "AtmosphereSky", "DEFAULT_NUM_WAVELENGTHS", "OZONE_CROSS_SECTION_10NM", "default_atmosphere",
    "wavelengths", "transmittance_to_space", "sun_irradiance_at", "sky_radiance", "aerial_perspective",
]
