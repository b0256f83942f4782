"""Drawing one sample: its parameters (one random stream per parameter), its scene dictionary and
labels, and the dry check of the scenes a config can draw."""

from __future__ import annotations

import math
import zlib
from typing import Any

import numpy as np

from cloudfit.dataset.config import DatasetConfig, drawn_keys

ID_DIGITS = 7


def sample_id(index: int) -> str:
    return f"{index:0{ID_DIGITS}d}"


def _rng(global_seed: int, index: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([global_seed, index], spawn_key=(zlib.crc32(name.encode()),)))


def draw_parameters(cfg: DatasetConfig, global_seed: int, index: int) -> dict[str, Any]:
    """Every drawn parameter of sample ``index`` (one independent stream per parameter)."""
    out: dict[str, Any] = {}
    for section in ("cloud", "medium", "sun", "sky", "camera", "render"):
        for key, dist, drawn in drawn_keys(getattr(cfg, section)):
            name = f"{section}.{key}"
            out[name] = dist.draw(_rng(global_seed, index, name), integer=drawn.base is int)
    seeds = _rng(global_seed, index, "seeds").integers(0, 2**31 - 1, size=2)
    out["cloud.seed"] = int(seeds[0])
    out["render.pattern_seed"] = int(seeds[1])
    return out


def _scattering_angle_deg(sun_el: float, sun_az: float, eye: np.ndarray, centre: np.ndarray) -> float:
    e, a = math.radians(sun_el), math.radians(sun_az)
    to_sun = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    to_eye = eye - centre
    to_eye = to_eye / np.linalg.norm(to_eye)
    # light travels sun -> cloud -> eye: angle between propagation directions -to_sun and to_eye
    return float(math.degrees(math.acos(float(np.clip(np.dot(-to_sun, to_eye), -1.0, 1.0)))))


def scene_dict(cfg: DatasetConfig, p: dict[str, Any], balls, position, look_at) -> dict:
    """The scene dictionary (``cloudfit.scene`` format) of drawn parameters ``p``, the cloud's balls
    and the camera's position and look-at point (km)."""
    cam = cfg.camera
    scene: dict[str, Any] = {
        "density": {"metaballs": [{"centre": [float(x) for x in c], "radius": float(r), "density": float(d)}
                                  for c, r, d in zip(balls.centres, balls.radii, balls.densities, strict=True)],
                    "resolution": int(cfg.cloud.resolution), "density_scale": float(p["cloud.density_scale"])},
        "medium": {"extinction_scale": float(p["medium.extinction_scale"]), "albedo": float(p["medium.albedo"]),
                   "phase": p["medium.phase"], "g": float(p["medium.g"]),
                   "rayleigh_fraction": float(p["medium.rayleigh_fraction"])},
        "sun": {"elevation_deg": float(p["sun.elevation_deg"]), "azimuth_deg": float(p["sun.azimuth_deg"]),
                "irradiance": [float(x) * p["sun.intensity"] for x in cfg.sun.irradiance]},
        "camera": {"position": [float(x) for x in position], "look_at": [float(x) for x in look_at], "up": [0.0, 0.0, 1.0],
                   "fov_deg": float(p["camera.fov_deg"]), "width": int(cam.width), "height": int(cam.height)},
        "render": {"step_voxels": cfg.render.step_voxels, "multiple_scattering": p["render.multiple_scattering"],
                   "sky_elements": cfg.render.sky_elements, "max_order": cfg.render.max_order,
                   "pattern_size": cfg.render.pattern_size, "pattern_ratio": cfg.render.pattern_ratio,
                   "pattern_seed": p["render.pattern_seed"], "ms_downsample": cfg.render.ms_downsample,
                   "aerial_perspective": cfg.render.aerial_perspective, "dtype": cfg.render.dtype, "device": "cpu"},
        "output": {"aovs": bool(cfg.output.aovs)},
    }
    if p["sky.model"] == "constant":
        scene["sky"] = {"model": "constant", "radiance": [float(x) * p["sky.brightness"] for x in cfg.sky.radiance]}
    else:
        scene["sky"] = {"model": "atmosphere", "altitude_km": float(p["sky.altitude_km"]),
                        "ground_albedo": float(p["sky.ground_albedo"])}
    if not cfg.output.auto_exposure:
        scene["output"]["exposure"] = float(cfg.output.exposure)
    return scene


def sample_scene(cfg: DatasetConfig, global_seed: int, index: int) -> tuple[dict, dict]:
    """(scene dictionary for ``cloudfit.scene.parse_scene``, labels) of one sample: grows the cloud,
    frames the camera. Labels hold every drawn parameter plus derived ones (cloud extent, eye
    position, scattering angle)."""
    from cloudfit.model_cli import frame_camera
    from cloudfit.modelling import CLOUD_TYPES, grow_cloud

    p = draw_parameters(cfg, global_seed, index)
    ctype = p["cloud.type"]
    balls = grow_cloud(ctype, seed=p["cloud.seed"], n_balls=p["cloud.n_balls"], levels=p["cloud.levels"],
                       flat_bottom=p["cloud.flat_bottom"], mc_resolution=cfg.cloud.mc_resolution)
    cam = cfg.camera
    position, look_at = frame_camera(balls, fov_deg=p["camera.fov_deg"], fill=p["camera.fill"],
                                     azimuth_deg=p["camera.azimuth_deg"], elevation_deg=p["camera.elevation_deg"])
    raised = position[2] < cam.min_height_km
    if raised:
        position[2] = float(cam.min_height_km)
    lo, hi = balls.bounds()
    scene = scene_dict(cfg, p, balls, position, look_at)
    eye, centre = np.array(position), np.array(look_at)
    labels: dict[str, Any] = {"id": sample_id(index), "index": int(index), "seed": [int(global_seed), int(index)]}
    for k, v in p.items():
        labels[k.replace(".", "_", 1)] = v
    labels.update({
        "cloud_type_index": list(CLOUD_TYPES).index(ctype),
        "cloud_n_balls_actual": len(balls),
        "cloud_lower_km": [float(x) for x in lo],
        "cloud_upper_km": [float(x) for x in hi],
        "cloud_width_km": float(max(hi[0] - lo[0], hi[1] - lo[1])),
        "cloud_height_km": float(hi[2] - lo[2]),
        "camera_position_km": [float(x) for x in position],
        "camera_look_at_km": [float(x) for x in look_at],
        "camera_distance_km": float(np.linalg.norm(eye - centre)),
        "camera_raised": bool(raised),
        "scattering_angle_deg": _scattering_angle_deg(p["sun.elevation_deg"], p["sun.azimuth_deg"], eye, centre),
    })
    return scene, labels


def _probe_scene(cfg: DatasetConfig) -> None:
    """Validate, without growing or rendering anything, the scene dictionaries the config can
    produce: sample 0's parameters, then each drawn parameter in turn at every end of its range and
    every choice (with a stand-in ball for the cloud), so a config the renderer would refuse fails
    before the first sample."""
    from cloudfit.modelling import Metaballs
    from cloudfit.scene import parse_scene

    ball = Metaballs(np.array([[0.0, 0.0, 1.5]]), np.array([0.5]), np.array([1.0]))
    base = draw_parameters(cfg, cfg.dataset.seed, 0)
    variants = [base]
    for section in ("cloud", "medium", "sun", "sky", "camera", "render"):
        for key, dist, _ in drawn_keys(getattr(cfg, section)):
            if dist.kind != "fixed":
                for x in dist.support():
                    variants.append({**base, f"{section}.{key}": x})
    for p in variants:
        parse_scene(scene_dict(cfg, p, ball, [0.0, -5.0, 1.5], [0.0, 0.0, 1.5]),
                    file=f"{cfg.source or 'config'} (the scenes it draws)")
