"""``cloudfit model``: grow a fractal metaball cloud and write a scene TOML plus its metaballs.

``model_command("cumulus", 3, "cloud.toml")`` writes ``cloud_metaballs.npz`` (keys centres, radii,
densities; km) and ``cloud.toml``, a complete scene (density, medium, sun, sky, camera) whose camera
frames the cloud from slightly below its middle.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from cloudfit.gridio import GridWriteError, check_output_path, save_metaballs
from cloudfit.modelling import Metaballs, ModellingError, _check_seed, grow_cloud

FOV_DEG = 40.0
CAMERA_AZIMUTH_DEG = -90.0  # camera on the -y side looking along +y (the sun is at azimuth 30 deg)
CAMERA_ELEVATION_DEG = -5.0  # slightly below the cloud's centre, looking a little up


def frame_camera(balls: Metaballs, fov_deg: float = FOV_DEG, fill: float = 0.8,
                 azimuth_deg: float = CAMERA_AZIMUTH_DEG, elevation_deg: float = CAMERA_ELEVATION_DEG):
    """Camera (position, look_at), km, that frames the balls' bounding sphere in ``fill`` of the
    vertical field of view, at least 2 cloud widths away, from slightly below the centre."""
    lo, hi = balls.bounds()
    centre = (lo + hi) / 2.0
    radius = float(np.linalg.norm(hi - lo)) / 2.0
    width = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    dist = max(radius / math.tan(math.radians(fov_deg) * fill / 2.0), 2.0 * width)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    position = centre + dist * direction
    return [round(float(v), 4) for v in position], [round(float(v), 4) for v in centre]


def scene_dict(metaballs_file: str, balls: Metaballs, resolution: int = 96) -> dict:
    position, look_at = frame_camera(balls)
    return {
        "density": {"metaballs_file": metaballs_file, "resolution": int(resolution)},
        "medium": {"extinction_scale": 40.0, "albedo": 0.99, "phase": "cornette_shanks", "g": 0.85,
                   "rayleigh_fraction": 0.05},
        "sun": {"elevation_deg": 45.0, "azimuth_deg": 30.0, "irradiance": [1.0, 1.0, 1.0]},
        "sky": {"model": "constant", "radiance": [0.05, 0.08, 0.15]},
        "camera": {"position": position, "look_at": look_at, "up": [0.0, 0.0, 1.0], "fov_deg": FOV_DEG,
                   "width": 128, "height": 128},
    }


def model_command(cloud_type: str, seed: int, output: str, n_balls: int | None = None, levels: int | None = None,
                  flat_bottom: float | None = None) -> pathlib.Path:
    """Grow a cloud of ``cloud_type`` with ``seed`` and write the scene TOML ``output`` and
    ``<stem>_metaballs.npz`` beside it. Returns the TOML's path."""
    import tomli_w

    seed = _check_seed(seed)
    out = pathlib.Path(output)
    if out.suffix.lower() != ".toml":
        raise ModellingError(f"output: expected a path ending in .toml, got {str(output)!r}; "
                             f"pass e.g. -o {out.with_suffix('.toml').name}")
    check_output_path(out, "scene TOML", create_parents=True)  # fail before the growth, not after it
    overrides = {}
    if levels is not None:
        overrides["levels"] = levels
    if flat_bottom is not None:
        overrides["flat_bottom"] = flat_bottom
    balls = grow_cloud(cloud_type, seed=seed, n_balls=n_balls, **overrides)
    npz = out.with_name(f"{out.stem}_metaballs.npz")
    save_metaballs(npz, balls)
    text = tomli_w.dumps(scene_dict(npz.name, balls))
    header = (f"# cloudfit model --type {cloud_type} --seed {seed}: {len(balls)} metaballs (km), "
              f"Nishita et al. 1996 section 4 growth\n")
    try:
        from cloudfit.fsutil import write_atomic

        write_atomic(out, header + text)
    except OSError as e:
        raise GridWriteError(f"{out}: cannot write the scene TOML ({e.strerror or e}); "
                             "choose a writable directory") from e
    return out
