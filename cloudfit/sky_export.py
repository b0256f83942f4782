"""Export the model sky as an equirectangular linear OpenEXR (``cloudfit sky ...``) plus a PNG preview.

Equirectangular convention (Blender/Cycles' ``direction_to_equirectangular``, so our files and Blender
world panoramas such as the shared ``blender_world_sunrise.exr`` line up pixel for pixel):

* column u in [0, 1) (pixel ``i`` has u = (i + 0.5) / width) maps to world azimuth
  ``phi = 180 deg - 360 deg * u``: the **left edge is azimuth 180 deg (-x)**, the image centre is
  azimuth 0 (+x), u = 0.25 is +90 deg (+y), u = 0.75 is -90 deg (-y); azimuth (counter-clockwise from
  +x towards +y, as in ``forward.lights.direction_from_angles``) **decreases to the right**, which is
  what an observer inside the sphere looking outward sees (not mirrored);
* row v (pixel ``j`` has v = (j + 0.5) / height) maps to elevation ``90 deg - 180 deg * v``: zenith at
  the top, nadir at the bottom.

Pixel values are linear sRGB radiance in the units of ``forward.atmosphere`` (TOA sun luminance
Y = 1, per sr), float32, the sun's disc excluded unless ``sun_disc=True`` (then the disc's radiance,
sun irradiance / disc solid angle, is spread over the pixels whose centres fall in the disc, or the
one nearest pixel). Below the horizon: the Lambertian ground of ``ground_albedo`` seen through the air.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from cloudfit.imageio import auto_exposure, check_writable, write_exr, write_png_preview
from forward.atmosphere import Atmosphere, AtmosphereSky, default_atmosphere
from forward.lights import direction_from_angles


def equirect_directions(width: int, height: int, dtype=None, device=None, rows: str = "centres") -> torch.Tensor:
    """Unit world directions (height, width, 3) of the pixel centres (convention in the module doc).
    ``rows = "poles"``: row j at elevation 90 - 180 j / (height - 1) degrees instead, the first and the
    last row on the poles, where Mitsuba's envmap looks its rows up (it scales v by height - 1);
    the columns are the same."""
    if rows not in ("centres", "poles"):
        raise ValueError(f"rows must be 'centres' or 'poles', got {rows!r}")
    dtype = dtype or torch.get_default_dtype()
    u = (torch.arange(width, dtype=torch.float64) + 0.5) / width
    if rows == "centres":
        v = (torch.arange(height, dtype=torch.float64) + 0.5) / height
    else:
        v = torch.arange(height, dtype=torch.float64) / max(height - 1, 1)
    az = math.pi - 2.0 * math.pi * u
    el = 0.5 * math.pi - math.pi * v
    E, A = torch.meshgrid(el, az, indexing="ij")
    d = torch.stack((torch.cos(E) * torch.cos(A), torch.cos(E) * torch.sin(A), torch.sin(E)), -1)
    return d.to(dtype=dtype, device=device)


def equirect_pixel(direction, width: int, height: int) -> tuple[float, float]:
    """Continuous pixel coordinates (x, y) (0 at the left/top edge) of a world direction."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    az = math.atan2(d[1], d[0])
    el = math.asin(max(-1.0, min(1.0, d[2])))
    u = ((math.pi - az) / (2.0 * math.pi)) % 1.0
    v = (0.5 * math.pi - el) / math.pi
    return u * width, v * height


def sky_image(sun_elevation_deg: float, sun_azimuth_deg: float, width: int = 1024, height: int = 512,
              altitude_km: float = 0.0, ground_albedo=0.1, atmosphere: Atmosphere | None = None,
              lut_size: tuple[int, int] | None = None, sun_disc: bool = False) -> np.ndarray:
    """The model sky as a float32 (height, width, 3) linear RGB equirectangular image (the
    ``AtmosphereSky`` LUT defaults to (elevation, relative azimuth) nodes no finer than the image,
    at most 128 x 128)."""
    from forward.budget import check_memory

    check_memory(float(width) * height * 4 * 3 * 10, f"a {width}x{height} sky image", "lower --width / --height")
    if lut_size is None:
        lut_size = (max(16, min(128, 2 * (height // 4))), max(16, min(128, width // 4)))
    sun = direction_from_angles(float(sun_elevation_deg), float(sun_azimuth_deg)).to(torch.float32)
    with torch.no_grad():
        sky = AtmosphereSky(sun, altitude_km=altitude_km, ground_albedo=ground_albedo,
                            atmosphere=atmosphere if atmosphere is not None else default_atmosphere(),
                            lut_size=lut_size)
        d = equirect_directions(width, height, torch.float32)
        img = sky.radiance(d).numpy().astype(np.float32)
        if sun_disc:
            radius = sky.atmosphere.sun_angular_radius_rad
            e = sky.sun_irradiance().numpy()
            cosang = (d @ sky.sun_direction).numpy()
            inside = cosang >= math.cos(radius)
            # pixel solid angles (equirect: cos(el) dphi dtheta)
            el = 0.5 * math.pi - math.pi * (np.arange(height) + 0.5) / height
            pix = (2.0 * math.pi / width) * (math.pi / height) * np.cos(el)[:, None] * np.ones((1, width))
            if not inside.any():
                x, y = equirect_pixel(sky.sun_direction.numpy(), width, height)
                inside = np.zeros((height, width), bool)
                inside[min(height - 1, int(y)), min(width - 1, int(x))] = True
            # spread the disc's irradiance over the covered pixels (energy kept: sum L dOmega = E)
            img[inside] += (e / float(pix[inside].sum())).astype(np.float32)
    return img


def export_sky(path, sun_elevation_deg: float, sun_azimuth_deg: float, width: int = 1024, height: int = 512,
               altitude_km: float = 0.0, ground_albedo=0.1, exposure: float | None = None,
               atmosphere: Atmosphere | None = None, sun_disc: bool = False) -> Path:
    """Write the sky for a sun at (elevation, azimuth) degrees as an equirectangular linear EXR at
    ``path`` and an sRGB PNG preview next to it (same name, ``.png``).

    Args:
        path: output ``.exr`` path.
        sun_elevation_deg, sun_azimuth_deg: sun position (azimuth counter-clockwise from +x to +y);
            elevations below 0 give twilight skies.
        width, height: image size (2:1 for a full sphere).
        altitude_km: observer altitude above the ground.
        ground_albedo: Lambertian ground albedo (scalar, or a spectral tensor of the atmosphere's
            ``num_wavelengths``).
        exposure: PNG preview exposure in stops; None picks one from the image (the 99th luminance
            percentile of the sky above the horizon maps to 0.9). The EXR is never scaled.
        atmosphere: the ``forward.atmosphere.Atmosphere`` (default constants when None).
        sun_disc: add the sun's disc to the EXR (and preview).
    Returns:
        the EXR path.
    """
    target = check_writable(path, "sky EXR")
    img = sky_image(sun_elevation_deg, sun_azimuth_deg, width, height, altitude_km, ground_albedo,
                    atmosphere, sun_disc=sun_disc)
    write_exr(target, img)
    if exposure is None:
        exposure = auto_exposure(img[: max(1, height // 2)], 99.0)
    write_png_preview(target.with_suffix(".png"), img, exposure=exposure)
    return target


__all__ = ["export_sky", "sky_image", "equirect_directions", "equirect_pixel"]
