"""Emitters and the medium's optical properties, kept separate from the density data.

Directions: ``Sun.direction`` points from the scene **towards** the sun; light travels along
``-direction``. Irradiance and radiance are RGB (linear), see ``forward`` for units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from forward.types import RGB, Float, Points, ScalarLike, Tensor, Vector3


def direction_from_angles(elevation_deg: float | Float[Tensor, "*batch"],
                          azimuth_deg: float | Float[Tensor, "*batch"]) -> Float[Tensor, "*batch 3"]:
    """Unit vector towards a body at ``elevation`` above the horizon (degrees) and ``azimuth``
    measured counter-clockwise from world +x towards +y (degrees). Accepts tensors (differentiable):
    numbers give (3,), angle tensors of one shape (...) give (..., 3)."""
    el = torch.deg2rad(torch.as_tensor(elevation_deg, dtype=torch.get_default_dtype()))
    if not isinstance(azimuth_deg, torch.Tensor):  # any finite angle: reduced exactly in float64 first
        azimuth_deg = math.fmod(float(azimuth_deg), 360.0)
    az_deg = torch.as_tensor(azimuth_deg, dtype=el.dtype)
    az = torch.deg2rad(torch.remainder(az_deg, 360.0))  # |az| of 1e38 would leave cos/sin no precision
    return torch.stack((torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)), -1)


def angles_from_direction(direction: Vector3) -> tuple[float, float]:
    """Inverse of ``direction_from_angles`` for one direction (3,): (elevation, azimuth) in degrees."""
    d = direction / direction.norm()
    return math.degrees(math.asin(float(d[2].clamp(-1, 1)))), math.degrees(math.atan2(float(d[1]), float(d[0])))


@dataclass
class Sun:
    """Directional light: unit ``direction`` towards the sun (3,), RGB ``irradiance`` (3,) on a plane
    normal to the beam, at the cloud (after the air, if an atmosphere is used). Both accept tensors
    with ``requires_grad`` (the render is differentiable in the sun direction and irradiance)."""

    direction: Vector3
    irradiance: RGB


@dataclass
class ConstantSky:
    """Uniform sky radiance (RGB, (3,)) from every direction, including below the horizon unless
    ``ground_radiance`` (RGB, (3,)) is given for the lower hemisphere. Both accept tensors with
    ``requires_grad`` (gradients with respect to the sky radiance)."""

    radiance: RGB
    ground_radiance: RGB | None = None


@dataclass
class Medium:
    """Optical properties of cloud matter.

    extinction (km^-1) = ``extinction_scale`` x density; ``albedo`` is the single-scattering albedo
    (scattering / extinction); the phase function is ``rayleigh_fraction`` x Rayleigh +
    (1 - ``rayleigh_fraction``) x ``phase_model`` with parameter ``g``.

    The four numeric fields are scalars: a Python number, or a 0-d tensor, which may have
    ``requires_grad`` (the renderer is differentiable in all four); ``phase_model`` is a name."""

    extinction_scale: ScalarLike
    albedo: ScalarLike = 0.99
    g: ScalarLike = 0.85
    phase_model: str = "cornette_shanks"
    rayleigh_fraction: ScalarLike = 0.05


def constant_sky_radiance(sky: ConstantSky, directions: Points) -> Float[Tensor, "*batch 3"]:
    """Radiance (..., 3) arriving from ``directions`` (..., 3) (unit vectors towards the sky point)."""
    rad = sky.radiance.to(directions.dtype).expand(*directions.shape[:-1], 3)
    if sky.ground_radiance is None:
        return rad
    below = (directions[..., 2:3] < 0).to(directions.dtype)
    return rad * (1 - below) + sky.ground_radiance.to(directions.dtype) * below


ConstantSky.radiance_towards = constant_sky_radiance  # type: ignore[attr-defined]
