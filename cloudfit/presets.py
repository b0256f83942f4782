"""Built-in scenes (as scene dictionaries, validated like any TOML file).

``cumulus``: a fair-weather cumulus about 2 km wide with a flat base at 1 km, made of 24 metaballs
placed by hand (a deterministic stand-in that needs no growth step), lit by a 45 degree sun from
the camera's left and seen from 6 km away. Extinction 30 km^-1 per unit density gives optical
depths of roughly 20-40 through the core (a real small cumulus has 10-100).
"""

from __future__ import annotations

import copy

import numpy as np

from cloudfit.errors import CloudfitInputError


def _cumulus_balls() -> list[dict]:
    rng = np.random.default_rng(1996)
    balls = [
        ([0.0, 0.0, 1.45], 0.55, 1.0), ([0.45, 0.1, 1.4], 0.45, 1.0), ([-0.45, -0.05, 1.4], 0.45, 1.0),
        ([0.1, 0.35, 1.5], 0.4, 1.0), ([-0.1, -0.35, 1.45], 0.4, 1.0), ([0.05, 0.0, 1.9], 0.45, 1.0),
        ([0.35, -0.1, 1.85], 0.35, 1.0), ([-0.3, 0.1, 1.9], 0.35, 1.0), ([0.0, 0.05, 2.25], 0.3, 1.0),
    ]
    out = [dict(centre=list(map(float, c)), radius=float(r), density=float(d)) for c, r, d in balls]
    # small fringe balls on the upper surface
    for _ in range(15):
        theta = rng.uniform(0, 2 * np.pi)
        elev = rng.uniform(0.1, 1.3)
        rad = 0.75
        c = [0.9 * rad * np.cos(theta) * np.cos(elev), 0.6 * rad * np.sin(theta) * np.cos(elev), 1.45 + rad * np.sin(elev)]
        out.append(dict(centre=[float(x) for x in c], radius=float(rng.uniform(0.15, 0.25)),
                        density=float(rng.uniform(0.6, 1.0))))
    return out


PRESETS: dict[str, dict] = {
    "cumulus": {
        "density": {"metaballs": _cumulus_balls(), "resolution": 96},
        "medium": {"extinction_scale": 30.0, "albedo": 0.99, "phase": "cornette_shanks", "g": 0.85,
                   "rayleigh_fraction": 0.05},
        "sun": {"elevation_deg": 45.0, "azimuth_deg": 235.0, "irradiance": [1.0, 1.0, 1.0]},
        "sky": {"model": "constant", "radiance": [0.05, 0.08, 0.15]},
        "camera": {"position": [0.0, -6.0, 1.2], "look_at": [0.0, 0.0, 1.55], "up": [0.0, 0.0, 1.0],
                   "fov_deg": 30.0, "width": 128, "height": 128},
        "render": {"step_voxels": 0.5},
    },
}


def _fractal_cumulus() -> dict:
    """The paper-sized cumulus: 338 balls grown by the fractal method (seed 3), same lighting."""
    from cloudfit.modelling import grow_cloud

    balls = grow_cloud("cumulus", seed=3)
    scene = copy.deepcopy(PRESETS["cumulus"])
    scene["density"]["metaballs"] = [
        dict(centre=[float(x) for x in c], radius=float(r), density=float(d))
        for c, r, d in zip(balls.centres, balls.radii, balls.densities, strict=True)
    ]
    lo, hi = balls.bounds()
    mid = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    scene["camera"]["look_at"] = mid
    scene["camera"]["position"] = [mid[0], mid[1] - 6.0, mid[2] - 0.3]
    return scene


PRESET_NAMES = ("cumulus", "fractal_cumulus")


def preset(name: str) -> dict:
    """A deep copy of a built-in scene dictionary: ``cumulus`` (24 hand-placed balls) or
    ``fractal_cumulus`` (338 balls grown by the paper's fractal method)."""
    if name == "fractal_cumulus":
        return _fractal_cumulus()
    if name not in PRESETS:
        raise CloudfitInputError("unknown preset", key="--preset", expected=" or ".join(PRESET_NAMES), got=name)
    return copy.deepcopy(PRESETS[name])
