"""``cloudfit generate``: reproducible, labelled, resumable synthetic training data.

A dataset config (TOML, every key in docs/dataset.md) gives distributions for the scene parameters
(cloud type, ball count, g, albedo, extinction, sun, camera, sky). Sample ``i`` of a dataset with
global seed ``s`` depends only on ``(s, i)``: every drawn parameter has its own random stream
``numpy.random.SeedSequence([s, i], spawn_key=(crc32(name),))`` and the cloud is grown with a seed
drawn from it, so changing one distribution leaves the other parameters of every sample unchanged.
Rendering always runs on one torch thread, which makes a sample bit-identical on the same CPU and
library versions whichever process (in-process, local worker, Ray task) renders it.

Layout of a dataset directory::

    DATASET/dataset.json        format, config (with every default filled in), code version
    DATASET/manifest.jsonl      one line per sample, ordered by index (written when the run is complete)
    DATASET/manifest.parquet    the same as a table (when pyarrow is installed)
    DATASET/samples/0000042/    image.exr image.png mask.png scene.toml labels.json sample.json
    DATASET/.tmp/               samples being written (removed at the end)

Workers only render: they return a sample's files as bytes and the coordinating process commits
them: it writes them into ``.tmp/<id>-<pid>-<random>/`` (``sample.json``, holding every other
file's SHA-256, last), fsyncs and ``os.replace``-s the directory to ``samples/<id>``. A kill at any
moment therefore leaves each sample whole or absent, and no orphaned worker can write afterwards. A
rerun deletes ``.tmp``, re-checks the committed samples, renders only the missing ids and derives the
manifest from the sample directories, so it ends with the same bytes as an uninterrupted run.

Public API: ``load_config``, ``parse_config``, ``DEFAULT_CONFIG_TOML``, ``draw_parameters``,
``sample_scene``, ``render_sample_files``, ``commit_sample``, ``render_sample``, ``generate``,
``verify``, ``read_manifest``, ``add_generate_arguments``, ``generate_command``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import secrets
import shutil
import sys
import tempfile
import time
import tomllib
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from cloudfit.config import _check_value, apply_set, parse_section, section_doc, spec
from cloudfit.errors import CloudfitInputError

FORMAT_VERSION = 1
ID_DIGITS = 7
SAMPLE_FILES = ("image.exr", "image.png", "mask.png", "scene.toml", "labels.json")
CRASH_ENV = "CLOUDFIT_DATASET_CRASH_AT"  # tests: "<point>:<n>" makes the n-th pass through <point> os._exit(99)

# --------------------------------------------------------------------------------------------------
# Distributions
# --------------------------------------------------------------------------------------------------

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Dist:
    """A distribution of one scene parameter: ``fixed`` (value), ``uniform`` / ``log_uniform``
    (lo, hi; for integers uniform over lo..hi inclusive) or ``choice`` (values, weights)."""

    kind: str
    values: tuple
    weights: tuple | None = None

    def draw(self, rng: np.random.Generator, integer: bool = False):
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "uniform":
            lo, hi = self.values
            if integer:
                return int(rng.integers(lo, hi, endpoint=True))
            return float(rng.uniform(lo, hi))
        if self.kind == "log_uniform":
            lo, hi = self.values
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if self.kind == "choice":
            p = None if self.weights is None else np.asarray(self.weights, float) / float(sum(self.weights))
            return self.values[int(rng.choice(len(self.values), p=p))]
        raise AssertionError(self.kind)  # pragma: no cover

    def support(self) -> list:
        """Values that bound the support (endpoints, or every choice with non-zero weight)."""
        if self.kind == "choice" and self.weights is not None:
            return [v for v, w in zip(self.values, self.weights) if w > 0]
        return list(self.values)

    def to_toml(self):
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "choice":
            out: dict[str, Any] = {"choice": list(self.values)}
            if self.weights is not None:
                out["weights"] = list(self.weights)
            return out
        return {self.kind: list(self.values)}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _parse_dist(value: Any, meta: dict, where: str, file: str | None) -> Dist:
    """A scalar (fixed), ``[lo, hi]`` (uniform), a list of strings (uniform choice) or an inline
    table ``{uniform = [lo, hi]}``, ``{log_uniform = [lo, hi]}``, ``{choice = [...], weights = [...]}``."""
    kind = meta["kind"]  # dist_float, dist_int, dist_str
    base = kind[5:]
    form = "a number, [lo, hi], {uniform = [lo, hi]}, {log_uniform = [lo, hi]} or {choice = [...], weights = [...]}"
    if base == "str":
        form = "a string, a list of strings, or {choice = [...], weights = [...]}"

    def fail(msg: str, expected: str, got: Any = value, fix: str | None = None):
        raise CloudfitInputError(msg, file=file, key=where, expected=expected, got=got, fix=fix)

    def check(v: Any) -> Any:
        m = dict(meta, kind=base)
        if base == "float" and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        return _check_value(v, m, where, file)

    if isinstance(value, dict):
        keys = set(value)
        forms = keys & {"uniform", "log_uniform", "choice"}
        extra = keys - {"uniform", "log_uniform", "choice", "weights"}
        if extra:
            fail("unknown key in a distribution", "uniform, log_uniform or choice (+ weights)", sorted(extra)[0])
        if len(forms) != 1:
            fail("a distribution needs exactly one of uniform, log_uniform, choice", form)
        name = forms.pop()
        if "weights" in value and name != "choice":
            fail("weights belong to a choice", "{choice = [...], weights = [...]}")
        args = value[name]
        if name == "choice":
            if not isinstance(args, list) or not args:
                fail("empty or invalid choice", "a non-empty list of values", args)
            vals = tuple(check(v) for v in args)
            weights = value.get("weights")
            if weights is not None:
                if not (isinstance(weights, list) and len(weights) == len(vals) and all(_is_num(w) for w in weights)):
                    fail("bad weights", f"a list of {len(vals)} numbers", weights)
                if any(w < 0 or not math.isfinite(w) for w in weights) or sum(weights) <= 0:
                    fail("impossible weights", "finite weights >= 0 with a positive sum", weights)
                weights = tuple(float(w) for w in weights)
            return Dist("choice", vals, weights)
        if base == "str":
            fail(f"{name} is for numbers", "a string or {choice = [...]}", value)
        return _parse_range(name, args, meta, where, file, check, fail)
    if isinstance(value, list):
        if value and all(isinstance(v, str) for v in value):
            if base != "str":
                fail("invalid value", form)
            return Dist("choice", tuple(check(v) for v in value))
        if base == "str":
            fail("invalid value", form)
        return _parse_range("uniform", value, meta, where, file, check, fail)
    return Dist("fixed", (check(value),))


def _parse_range(name, args, meta, where, file, check, fail) -> Dist:
    base = meta["kind"][5:]
    if not (isinstance(args, list) and len(args) == 2 and all(_is_num(v) for v in args)):
        fail("invalid range", f"[lo, hi] (two numbers) for {name}", args)
    if base == "int" and not all(isinstance(v, int) for v in args):
        fail("invalid range", "two integers [lo, hi]", args)
    lo, hi = (check(v) for v in args)
    if lo > hi:
        fail("impossible range", "lo <= hi", args, fix=f"write [{args[1]}, {args[0]}]")
    if name == "log_uniform" and lo <= 0:
        fail("impossible range", "0 < lo <= hi for log_uniform", args)
    return Dist(name, (lo, hi))


def dist(kind: str, default: Any, **kw):
    """``spec`` for a drawn parameter: kind is float, int or str."""
    return spec(f"dist_{kind}", default, **kw)


# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


def _cloud_types() -> tuple[str, ...]:
    from cloudfit.modelling import CLOUD_TYPES

    return tuple(CLOUD_TYPES)


def _phase_models() -> tuple[str, ...]:
    from forward.phase import PHASE_MODELS

    return tuple(PHASE_MODELS)


def _ms_methods() -> tuple[str, ...]:
    from forward.render import MULTIPLE_SCATTERING_METHODS

    return tuple(MULTIPLE_SCATTERING_METHODS)


@dataclass
class DatasetSection:
    seed: int = spec("int", 0, min=0, doc="global seed; sample i is drawn from numpy SeedSequence([seed, i])")
    num_samples: int = spec("int", 16, min=1, max=100_000_000, doc="number of samples (ids 0 .. num_samples-1)")
    name: str = spec("str", "cloudfit-synthetic", doc="free text stored in dataset.json")


@dataclass
class CloudSection:
    type: Dist = dist("str", ["cumulus", "towering_cumulus"], choices=None, doc="cloud type(s): cumulus, towering_cumulus, cumulonimbus")
    n_balls: Dist = dist("int", [50, 150], min=1, max=100_000, doc="total metaballs (base + grown); >= the type's base balls (9, 15, 44)")
    levels: Dist = dist("int", 2, min=0, max=12, doc="fractal growth levels")
    flat_bottom: Dist = dist("float", 0.9, min=0.0, max=1.0, doc="suppression of growth on downward faces (0..1)")
    mc_resolution: int = spec("int", 32, min=8, max=512, doc="marching-cubes voxels along the longest axis during growth")
    resolution: int = spec("int", 48, min=4, max=1024, doc="density voxels along the cloud's longest axis for rendering")
    density_scale: Dist = dist("float", 1.0, min=0.0, min_exclusive=True, doc="multiplies every ball's density")


@dataclass
class MediumDistSection:
    extinction_scale: Dist = dist("float", {"log_uniform": [20.0, 80.0]}, min=0.0, min_exclusive=True, unit="km^-1",
                                  doc="extinction per unit density")
    albedo: Dist = dist("float", [0.95, 1.0], min=0.0, max=1.0, doc="single-scattering albedo")
    g: Dist = dist("float", [0.75, 0.9], min=-1.0, max=1.0, min_exclusive=True, max_exclusive=True,
                   doc="phase asymmetry (Cornette-Shanks g of the paper)")
    phase: Dist = dist("str", "cornette_shanks", doc="phase function model(s), see docs/scene-format.md")
    rayleigh_fraction: Dist = dist("float", 0.05, min=0.0, max=1.0, doc="weight of the Rayleigh lobe")


@dataclass
class SunDistSection:
    elevation_deg: Dist = dist("float", [10.0, 70.0], min=-90.0, max=90.0, unit="deg", doc="sun elevation above the horizon")
    azimuth_deg: Dist = dist("float", [0.0, 360.0], unit="deg", doc="sun azimuth, counter-clockwise from +x")
    intensity: Dist = dist("float", 1.0, min=0.0, unit="x irradiance", doc="multiplies irradiance (sky.model = constant)")
    irradiance: list = spec("rgb", [1.0, 1.0, 1.0], min=0.0, unit="radiance x sr", doc="RGB sun irradiance at intensity 1 (sky.model = constant)")


@dataclass
class SkyDistSection:
    model: Dist = dist("str", "constant", choices=("constant", "atmosphere"), doc="constant or atmosphere (Rayleigh + Mie)")
    radiance: list = spec("rgb", [0.05, 0.08, 0.15], min=0.0, unit="radiance", doc="constant sky radiance at brightness 1")
    brightness: Dist = dist("float", [0.5, 1.5], min=0.0, unit="x radiance", doc="multiplies the constant sky radiance")
    altitude_km: Dist = dist("float", 0.0, min=-0.4, max=50.0, unit="km", doc="altitude of z = 0 (sky.model = atmosphere)")
    ground_albedo: Dist = dist("float", 0.1, min=0.0, max=1.0, doc="grey ground albedo (sky.model = atmosphere)")


@dataclass
class CameraDistSection:
    azimuth_deg: Dist = dist("float", [0.0, 360.0], unit="deg", doc="direction from the cloud centre to the eye, ccw from +x")
    elevation_deg: Dist = dist("float", [-10.0, 15.0], min=-89.0, max=89.0, unit="deg", doc="eye elevation seen from the cloud centre")
    fill: Dist = dist("float", [0.6, 0.95], min=0.05, max=1.5, doc="share of the vertical field of view the cloud's bounding sphere fills")
    fov_deg: Dist = dist("float", 40.0, min=1.0, max=120.0, unit="deg", doc="vertical field of view")
    width: int = spec("int", 64, min=8, max=4096, unit="px", doc="image width")
    height: int = spec("int", 64, min=8, max=4096, unit="px", doc="image height")
    min_height_km: float = spec("float", 0.05, unit="km", doc="eyes below this height are raised to it")


@dataclass
class RenderDistSection:
    multiple_scattering: Dist = dist("str", "diffusion", doc="none, reference_pattern, diffusion, reference_pattern+diffusion, auto")
    step_voxels: float = spec("float", 0.5, min=0.0, min_exclusive=True, doc="ray-march step in voxel edges")
    sky_elements: int = spec("int", 0, min=0, doc="sky elements for sky light on the cloud (0 = off; 6, 14, 26)")
    max_order: int = spec("int", 3, min=1, max=64, doc="highest order of the reference pattern")
    pattern_size: int = spec("int", 11, min=3, max=41, doc="reference pattern sample space in voxels")
    pattern_ratio: float = spec("float", 0.8, min=0.0, max=1.0, min_exclusive=True, doc="kept share of the pattern's paths")
    ms_downsample: int = spec("int", 2, min=1, max=8, doc="multiple scattering on a grid this many times coarser")
    aerial_perspective: bool = spec("bool", True, doc="air between cloud and eye (sky.model = atmosphere)")
    dtype: str = spec("str", "float32", choices=("float32", "float64"), doc="tensor precision")


@dataclass
class OutputDistSection:
    png: bool = spec("bool", True, doc="write image.png (sRGB preview) and mask.png")
    exposure: float = spec("float", 1.0, unit="stops", doc="PNG exposure (2^exposure x linear), the same for every sample")
    auto_exposure: bool = spec("bool", False, doc="per-image automatic PNG exposure instead (stored as label png_exposure)")
    aovs: bool = spec("bool", True, doc="write depth, mask and per-order radiance layers into image.exr")
    mask_alpha: float = spec("float", 0.05, min=0.0, max=1.0, min_exclusive=True, max_exclusive=True,
                             doc="cloud mask = alpha > mask_alpha")
    fsync: bool = spec("bool", True, doc="fsync each sample before it is renamed into place (power-loss safety)")


SECTIONS: dict[str, type] = {
    "dataset": DatasetSection,
    "cloud": CloudSection,
    "medium": MediumDistSection,
    "sun": SunDistSection,
    "sky": SkyDistSection,
    "camera": CameraDistSection,
    "render": RenderDistSection,
    "output": OutputDistSection,
}


@dataclass
class DatasetConfig:
    dataset: DatasetSection
    cloud: CloudSection
    medium: MediumDistSection
    sun: SunDistSection
    sky: SkyDistSection
    camera: CameraDistSection
    render: RenderDistSection
    output: OutputDistSection
    source: str | None = None

    def to_dict(self) -> dict:
        """Plain TOML-able dictionary with every default filled in (parse_config(to_dict()) == self)."""
        out: dict[str, dict] = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            d = {}
            for f in dataclasses.fields(sec):
                v = getattr(sec, f.name)
                if isinstance(v, Dist):
                    v = v.to_toml()
                if v is not None:
                    d[f.name] = v
            out[name] = d
        return out


def _parse_section(cls, data: Any, section: str, file: str | None):
    """``cloudfit.config.parse_section`` (unknown keys rejected) with drawn parameters (``dist_*``)."""
    return parse_section(cls, data, section, file, extra_kinds={"dist_": _parse_dist})


def parse_config(data: dict, file: str | None = None) -> DatasetConfig:
    """Validate a dataset config dictionary: unknown sections/keys, types, ranges, impossible
    combinations (e.g. fewer balls than a cloud type's base balls) all raise ``CloudfitInputError``."""
    if not isinstance(data, dict):
        raise CloudfitInputError("a dataset config must be a table of sections", file=file)
    for key in data:
        if key not in SECTIONS:
            raise CloudfitInputError("unknown section", file=file, key=key, fix="known sections: " + ", ".join(SECTIONS))
    parts = {name: _parse_section(cls, data.get(name), name, file) for name, cls in SECTIONS.items()}
    cfg = DatasetConfig(**parts, source=file)
    _check_combinations(cfg, file)
    return cfg


def _check_choices(d: Dist, allowed: tuple, where: str, file: str | None) -> None:
    for v in d.values:
        if v not in allowed:
            raise CloudfitInputError("invalid value", file=file, key=where, expected="one of " + ", ".join(map(repr, allowed)), got=v)


def _check_combinations(cfg: DatasetConfig, file: str | None) -> None:
    from cloudfit.modelling import CLOUD_TYPES

    _check_choices(cfg.cloud.type, _cloud_types(), "cloud.type", file)
    _check_choices(cfg.medium.phase, _phase_models(), "medium.phase", file)
    _check_choices(cfg.render.multiple_scattering, _ms_methods(), "render.multiple_scattering", file)
    types = cfg.cloud.type.support()
    need = max(CLOUD_TYPES[t].n_base for t in types)
    lo = min(cfg.cloud.n_balls.support())
    if lo < need:
        worst = max(types, key=lambda t: CLOUD_TYPES[t].n_base)
        raise CloudfitInputError("impossible range", file=file, key="cloud.n_balls",
                                 expected=f"at least {need} balls (the base balls of {worst!r})", got=cfg.cloud.n_balls.to_toml(),
                                 fix=f"raise the lower bound to >= {need} or drop {worst!r} from cloud.type")
    c = cfg.camera
    if c.width * c.height > 4096 * 4096:  # pragma: no cover - each is already <= 4096
        raise CloudfitInputError("image too large", file=file, key="camera.width")
    fov_hi, fill_hi = max(c.fov_deg.support()), max(c.fill.support())
    if fov_hi * fill_hi >= 179.0:
        raise CloudfitInputError("impossible range", file=file, key="camera.fill",
                                 expected="fov_deg x fill < 179 deg", got=[fov_hi, fill_hi])


def load_config(path: str | os.PathLike | None = None, overrides: dict | None = None,
                sets: list[str] | None = None) -> DatasetConfig:
    """Read and validate a dataset TOML (None: the embedded default config). ``overrides`` maps
    "section.key" to a value, ``sets`` are ``--set section.key=value`` strings
    (``cloudfit.config.apply_set``), both applied before validation."""
    if path is None:
        data, file = tomllib.loads(DEFAULT_CONFIG_TOML), "(default config)"
    else:
        p = Path(path)
        file = str(p)
        if not p.is_file():
            raise CloudfitInputError("config file not found", file=file, fix="check the path, or omit --config for the default")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise CloudfitInputError(f"not valid TOML ({exc})", file=file) from None
    for dotted, value in (overrides or {}).items():
        section, key = dotted.split(".", 1)
        if not isinstance(data.get(section, {}), dict):
            raise CloudfitInputError("must be a table", file=file, key=section)
        data.setdefault(section, {})[key] = value
    for text in sets or []:
        apply_set(data, text, file=file)
    return parse_config(data, file=file)


DEFAULT_CONFIG_TOML = """\
# cloudfit generate: the embedded default dataset config (small scenes that render in well under a
# second each on one CPU core). Every key, its unit and default: docs/dataset.md.
# A drawn key takes a value (fixed), [lo, hi] (uniform), a list of strings (uniform choice), or
# {uniform = [lo, hi]}, {log_uniform = [lo, hi]}, {choice = [...], weights = [...]}.

[dataset]
seed = 0
num_samples = 16

[cloud]
type = ["cumulus", "towering_cumulus"]
n_balls = [50, 150]
levels = 2
flat_bottom = 0.9
mc_resolution = 32
resolution = 48

[medium]
extinction_scale = {log_uniform = [20.0, 80.0]}   # km^-1 per unit density
albedo = [0.95, 1.0]
g = [0.75, 0.9]

[sun]
elevation_deg = [10.0, 70.0]
azimuth_deg = [0.0, 360.0]

[sky]
model = "constant"
brightness = [0.5, 1.5]

[camera]
azimuth_deg = [0.0, 360.0]
elevation_deg = [-10.0, 15.0]
fill = [0.6, 0.95]
fov_deg = 40.0
width = 64
height = 64

[render]
multiple_scattering = "diffusion"   # all orders >= 2 by the diffusion solve (cheap); "auto" is ~10x slower

[output]
png = true
exposure = 1.0
"""


def config_markdown() -> str:
    """The key tables of docs/dataset.md."""
    lines = []
    for name, cls in SECTIONS.items():
        lines.append(f"\n### [{name}]\n")
        lines.append("| key | drawn? | default | unit | meaning |")
        lines.append("|---|---|---|---|---|")
        for key, kind, default, unit, doc in section_doc(cls):
            drawn = "yes" if kind.startswith("dist_") else kind
            if default.startswith("{") or default.startswith("["):
                default = default.replace("'", '"')
            lines.append(f"| `{key}` | {drawn} | `{default}` | {unit} | {doc} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# Sampling one scene
# --------------------------------------------------------------------------------------------------


def sample_id(index: int) -> str:
    return f"{index:0{ID_DIGITS}d}"


def _rng(global_seed: int, index: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([global_seed, index], spawn_key=(zlib.crc32(name.encode()),)))


def draw_parameters(cfg: DatasetConfig, global_seed: int, index: int) -> dict[str, Any]:
    """Every drawn parameter of sample ``index`` (one independent stream per parameter)."""
    out: dict[str, Any] = {}
    for section in ("cloud", "medium", "sun", "sky", "camera", "render"):
        sec = getattr(cfg, section)
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            if isinstance(v, Dist):
                name = f"{section}.{f.name}"
                out[name] = v.draw(_rng(global_seed, index, name), integer=f.metadata["kind"] == "dist_int")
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


def _scene_kind(section: str, key: str) -> str:
    from cloudfit import scene as scene_mod

    for f in dataclasses.fields(scene_mod.SECTIONS[section]):
        if f.name == key:
            return f.metadata["kind"]
    raise KeyError(f"{section}.{key}")  # pragma: no cover - the scene format lost a key


def scene_dict(cfg: DatasetConfig, p: dict[str, Any], balls, position, look_at) -> dict:
    """The scene dictionary (``cloudfit.scene`` format) of drawn parameters ``p``, the cloud's balls
    and the camera's position and look-at point (km)."""
    cam = cfg.camera
    scene: dict[str, Any] = {
        "density": {"metaballs": [{"centre": [float(x) for x in c], "radius": float(r), "density": float(d)}
                                  for c, r, d in zip(balls.centres, balls.radii, balls.densities)],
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
        g = float(p["sky.ground_albedo"])
        scene["sky"] = {"model": "atmosphere", "altitude_km": float(p["sky.altitude_km"]),
                        "ground_albedo": [g, g, g] if _scene_kind("sky", "ground_albedo") == "rgb" else g}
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


# --------------------------------------------------------------------------------------------------
# Rendering one sample
# --------------------------------------------------------------------------------------------------


@dataclass
class SampleFiles:
    """One rendered sample: its files as bytes (``sample.json`` not yet included), its labels, the
    code version that made it and per-stage timings (s, not stored)."""

    index: int
    files: dict[str, bytes]
    labels: dict[str, Any]
    code_sha256: str
    timings: dict[str, float]

    @property
    def id(self) -> str:
        return sample_id(self.index)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    prev = torch.get_num_threads()
    if prev != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if prev != n:
            torch.set_num_threads(prev)


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")


def _mask_png(mask: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray((mask.astype(np.uint8) * 255)).save(path, format="PNG")


def render_sample_files(config: DatasetConfig | dict, global_seed: int, index: int) -> SampleFiles:
    """Draw, grow, render and encode sample ``index``; returns the files as bytes. Pure: writes only
    in a private temporary directory, always renders on one torch thread (bit-exact on CPU)."""
    import tomli_w
    import torch

    from cloudfit.imageio import auto_exposure, write_exr, write_png_preview
    from cloudfit.scene import build_scene, parse_scene
    from forward.render import render

    cfg = config if isinstance(config, DatasetConfig) else parse_config(config)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    with _torch_threads(1):
        scene, labels = sample_scene(cfg, global_seed, index)
        t1 = time.perf_counter()
        timings["grow"] = t1 - t0
        sid = sample_id(index)
        header = (f"# cloudfit generate: sample {sid} of dataset seed {global_seed}, numpy SeedSequence([{global_seed}, {index}]); "
                  f"render with: cloudfit render scene.toml\n")
        toml_text = header + tomli_w.dumps(scene)
        # render exactly what is written: parse the TOML text back
        scfg = parse_scene(tomllib.loads(toml_text), file=f"sample {sid}")
        st = build_scene(scfg, device="cpu")
        t15 = time.perf_counter()
        timings["voxelise"] = t15 - t1
        hull = st.ray_hull()  # as `cloudfit render` does, so scene.toml reproduces the image exactly
        t2 = time.perf_counter()
        timings["ray_hull"] = t2 - t15
        with torch.no_grad():
            res = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, hull)
        t3 = time.perf_counter()
        timings["render"] = t3 - t2
        rgb = res.radiance.float().numpy()
        if not np.isfinite(rgb).all():
            raise RuntimeError(f"sample {sid}: render produced non-finite values")
        alpha = res.alpha.float().numpy()
        depth = res.depth.float().numpy()
        mask = alpha > cfg.output.mask_alpha
        layers: dict[str, np.ndarray] = {}
        if cfg.output.aovs:
            layers["depth"] = depth
            layers["mask"] = mask.astype(np.float32)
            for name, comp in res.components.items():
                layers[name] = comp.float().numpy()
        ext = st.density.values.float() * float(scene["medium"]["extinction_scale"])
        dz = float(st.density.spec.spacing[2])
        tau_col = (ext.sum(dim=2) * dz).numpy()
    exposure = auto_exposure(rgb) if cfg.output.auto_exposure else cfg.output.exposure
    labels.update({
        "coverage": float(mask.mean()),
        "alpha_mean": float(alpha.mean()),
        "max_vertical_optical_depth": float(tau_col.max()),
        "png_exposure": float(exposure),
        "components": sorted(res.components),
        "ms_method_chosen": str(res.info.get("chosen", scene["render"]["multiple_scattering"])),
    })
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory(prefix="cloudfit-sample-") as tmp:
        d = Path(tmp)
        write_exr(d / "image.exr", rgb, alpha, layers)
        if cfg.output.png:
            write_png_preview(d / "image.png", rgb, exposure)
            _mask_png(mask, d / "mask.png")
        for name in SAMPLE_FILES:
            if (d / name).exists():
                files[name] = (d / name).read_bytes()
    files["scene.toml"] = toml_text.encode("utf-8")
    files["labels.json"] = _json_bytes(labels)
    timings["encode"] = time.perf_counter() - t3
    return SampleFiles(int(index), files, labels, code_version()["source_sha256"], timings)


def _crash_point(name: str) -> None:
    spec_ = os.environ.get(CRASH_ENV)
    if not spec_:
        return
    point, _, count = spec_.partition(":")
    if point != name:
        return
    n = int(count or 1)
    _crash_point.counts[name] = _crash_point.counts.get(name, 0) + 1  # type: ignore[attr-defined]
    if _crash_point.counts[name] >= n:  # type: ignore[attr-defined]
        os._exit(99)


_crash_point.counts = {}  # type: ignore[attr-defined]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_sample(out_dir: str | os.PathLike, sample: SampleFiles, fsync: bool = True) -> Path:
    """Write a rendered sample into ``out_dir/.tmp/<id>-<pid>-<random>`` (sample.json with the
    files' SHA-256 last) and rename it atomically to ``out_dir/samples/<id>``. If that sample is
    already there (another process made it), keep it and drop this copy."""
    root = Path(out_dir)
    final = root / "samples" / sample.id
    tmp_root = root / ".tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    (root / "samples").mkdir(parents=True, exist_ok=True)
    tmp = tmp_root / f"{sample.id}-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    record = {"format": FORMAT_VERSION, "id": sample.id, "index": sample.index, "code_sha256": sample.code_sha256,
              "files": {}}
    try:
        for name in sorted(sample.files):
            data = sample.files[name]
            with open(tmp / name, "wb") as f:
                f.write(data)
                if fsync:
                    f.flush()
                    os.fsync(f.fileno())
            record["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
            _crash_point("mid_sample")
        meta = _json_bytes(record)
        with open(tmp / "sample.json", "wb") as f:
            f.write(meta)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        if fsync:
            _fsync_dir(tmp)
        _crash_point("before_rename")
        try:
            os.replace(tmp, final)
        except OSError:
            if final.is_dir() and _quick_check(final) is None:
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            raise
        if fsync:
            _fsync_dir(final.parent)
        _crash_point("after_rename")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def render_sample(config: DatasetConfig | dict, global_seed: int, index: int, out_dir: str | os.PathLike) -> Path:
    """Render sample ``index`` and commit it atomically to ``out_dir/samples/<id>``."""
    cfg = config if isinstance(config, DatasetConfig) else parse_config(config)
    return commit_sample(out_dir, render_sample_files(cfg, global_seed, index), fsync=cfg.output.fsync)


# --------------------------------------------------------------------------------------------------
# Code version
# --------------------------------------------------------------------------------------------------

_CODE_MODULES = ("cloudfit/__init__.py", "cloudfit/config.py", "cloudfit/dataset.py", "cloudfit/errors.py",
                 "cloudfit/gridio.py", "cloudfit/imageio.py", "cloudfit/model_cli.py", "cloudfit/modelling.py",
                 "cloudfit/scene.py")
_code_cache: dict | None = None


def code_version() -> dict[str, str]:
    """Versions that decide a sample's bytes: cloudfit's version, a SHA-256 of the source files that
    render (forward/*.py and cloudfit's scene, modelling, image and dataset modules) and the library
    versions."""
    global _code_cache
    if _code_cache is None:
        import OpenEXR
        import PIL
        import scipy
        import torch

        import cloudfit

        root = Path(cloudfit.__file__).resolve().parent.parent
        h = hashlib.sha256()
        paths = sorted(str(p.relative_to(root)) for p in (root / "forward").glob("*.py")) + list(_CODE_MODULES)
        for rel in sorted(paths):
            p = root / rel
            if p.is_file():
                h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
        try:
            import skimage

            sk = skimage.__version__
        except ImportError:  # pragma: no cover
            sk = "none"
        _code_cache = {"cloudfit": cloudfit.__version__, "source_sha256": h.hexdigest(), "torch": torch.__version__,
                       "numpy": np.__version__, "scipy": scipy.__version__, "scikit-image": sk,
                       "OpenEXR": getattr(OpenEXR, "__version__", "unknown"), "pillow": PIL.__version__,
                       "python": ".".join(map(str, sys.version_info[:3]))}
    return dict(_code_cache)


# --------------------------------------------------------------------------------------------------
# Dataset directory: preparation, state, manifest
# --------------------------------------------------------------------------------------------------


class DatasetError(RuntimeError):
    """A run failed (a sample's render raised, a worker died); committed samples stay valid."""


def _dataset_record(cfg: DatasetConfig) -> dict:
    return {"format": "cloudfit-dataset", "format_version": FORMAT_VERSION, "config": cfg.to_dict(),
            "code_version": code_version(),
            "files_per_sample": [n for n in SAMPLE_FILES if cfg.output.png or n not in ("image.png", "mask.png")] + ["sample.json"],
            "layout": "samples/<id>/ with id = index zero-padded to 7 digits; manifest.jsonl lists them in index order"}


def _write_atomic(path: Path, data: bytes, fsync: bool = True) -> None:
    from cloudfit.fsutil import write_atomic

    write_atomic(path, data, fsync=fsync)


def _config_without_count(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    d.get("dataset", {}).pop("num_samples", None)
    return d


def prepare_output(out_dir: str | os.PathLike, cfg: DatasetConfig, allow_code_change: bool = False) -> Path:
    """Check (before any rendering) that ``out_dir`` can hold this dataset: writable, and either new
    or made by the same config (``num_samples`` may grow) and code. Creates it and writes dataset.json."""
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise CloudfitInputError("the dataset output is not a directory", file=str(root), fix="choose a new directory with -o")
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CloudfitInputError(f"cannot write the dataset here ({exc.strerror or exc})", file=str(root),
                                 fix="choose a writable directory with -o") from None
    rec = _dataset_record(cfg)
    meta = root / "dataset.json"
    if meta.exists():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CloudfitInputError(f"unreadable dataset.json ({exc})", file=str(meta), fix="delete the directory or choose another") from None
        if old.get("format") != "cloudfit-dataset":
            raise CloudfitInputError("not a cloudfit dataset", file=str(meta))
        if _config_without_count(old.get("config", {})) != _config_without_count(rec["config"]):
            raise CloudfitInputError("this directory holds a dataset made with a different config", file=str(meta),
                                     fix="use the same config (only dataset.num_samples may grow) or a new -o directory")
        n_old = old["config"]["dataset"]["num_samples"]
        if cfg.dataset.num_samples < n_old:
            raise CloudfitInputError("the dataset already has more samples", file=str(meta), key="dataset.num_samples",
                                     expected=f">= {n_old}", got=cfg.dataset.num_samples)
        if old.get("code_version") != rec["code_version"] and not allow_code_change:
            diff = sorted(k for k in set(old.get("code_version", {})) | set(rec["code_version"])
                          if old.get("code_version", {}).get(k) != rec["code_version"].get(k))
            raise CloudfitInputError("this dataset was made by different code (" + ", ".join(diff) + "); new samples "
                                     "would not match the old ones bit for bit", file=str(meta),
                                     fix="use the same code, a new -o directory, or --allow-code-change")
        if old.get("code_version") != rec["code_version"]:
            rec["code_version"] = old["code_version"]  # keep the record of the code that made the first samples
            rec["code_version_resumed_with"] = code_version()
    data = _json_bytes(rec)
    if not meta.exists() or meta.read_bytes() != data:
        _write_atomic(meta, data)
    return root


def _quick_check(sample_dir: Path, hashes: bool = False) -> str | None:
    """None when a committed sample looks whole: sample.json readable, every file of the right size
    and, with ``hashes``, of the recorded SHA-256 (a corrupted file of the same size)."""
    try:
        rec = json.loads((sample_dir / "sample.json").read_text(encoding="utf-8"))
        for name, info in rec["files"].items():
            if (sample_dir / name).stat().st_size != info["bytes"]:
                return f"{name}: wrong size"
            if hashes and _sha256_file(sample_dir / name) != info["sha256"]:
                return f"{name}: SHA-256 differs from sample.json (corrupted)"
        if rec["id"] != sample_dir.name:
            return "sample.json id differs from the directory name"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"sample.json: {exc}"
    return None


def _is_ours(sample_dir: Path) -> bool:
    """A directory cloudfit wrote: its sample.json parses and names this sample."""
    try:
        rec = json.loads((sample_dir / "sample.json").read_text(encoding="utf-8"))
        return isinstance(rec, dict) and rec.get("id") == sample_dir.name and isinstance(rec.get("files"), dict)
    except (OSError, ValueError):
        return False


def _is_sample_name(name: str) -> bool:
    return len(name) == ID_DIGITS and name.isdigit()


def scan_samples(root: Path, num_samples: int, repair: bool = True) -> set[int]:
    """Indices of the whole samples under ``root/samples`` (every file checked against its SHA-256);
    with ``repair`` removes ``.tmp`` and broken sample directories that cloudfit wrote (they are
    rendered again). A directory with a sample's name but no sample.json of that sample is not
    ours: it is moved to ``root/unrecognised/`` (never deleted) and logged. Other entries of
    ``samples/`` are logged and left alone."""
    tmp_root = root / ".tmp"
    if repair and tmp_root.exists():
        stale = list(tmp_root.iterdir())
        if stale:
            _log.info(f"removing {len(stale)} unfinished sample(s) left in {tmp_root}")
        shutil.rmtree(tmp_root, ignore_errors=True)
    done: set[int] = set()
    sdir = root / "samples"
    if not sdir.is_dir():
        return done
    for entry in sorted(os.scandir(sdir), key=lambda e: e.name):
        if not _is_sample_name(entry.name):
            _log.info(f"samples/{entry.name} is not a cloudfit sample; left alone")
            continue
        idx = int(entry.name)
        problem = _quick_check(Path(entry.path), hashes=True)
        if problem is None:
            if idx < num_samples:
                done.add(idx)
            continue
        if repair and not _is_ours(Path(entry.path)):
            keep = root / "unrecognised"
            keep.mkdir(exist_ok=True)
            dest = keep / f"{entry.name}-{secrets.token_hex(4)}"
            os.replace(entry.path, dest)
            _log.info(f"samples/{entry.name} has no sample.json of that sample ({problem}); not cloudfit's: moved to {dest} "
                f"(inspect and delete it); rendering sample {entry.name}")
            continue
        if repair:
            _log.info(f"sample {entry.name} is broken ({problem}); rendering it again")
            tmp_root.mkdir(exist_ok=True)
            trash = tmp_root / f"broken-{entry.name}-{secrets.token_hex(4)}"
            os.replace(entry.path, trash)
            shutil.rmtree(trash, ignore_errors=True)
    return done


def _manifest_row(root: Path, idx: int) -> dict:
    sid = sample_id(idx)
    d = root / "samples" / sid
    meta = (d / "sample.json").read_bytes()
    rec = json.loads(meta)
    labels = json.loads((d / "labels.json").read_text(encoding="utf-8"))
    return {"id": sid, "index": idx, "seed": [labels["seed"][0], idx], "path": f"samples/{sid}",
            "sample_json_sha256": hashlib.sha256(meta).hexdigest(),
            "files": {k: v["sha256"] for k, v in rec["files"].items()}, "labels": labels}


def write_manifest(root: Path, num_samples: int, fsync: bool = True) -> Path:
    """Derive the manifest from the sample directories (index order) and write it atomically:
    manifest.jsonl always, manifest.parquet (flat label columns) when pyarrow is installed."""
    rows = [_manifest_row(root, i) for i in range(num_samples)]
    text = "".join(json.dumps(r, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n" for r in rows)
    _crash_point("before_manifest")
    path = root / "manifest.jsonl"
    _write_parquet(root, rows, fsync)
    _write_atomic(path, text.encode("utf-8"), fsync)  # last: a present manifest.jsonl means a complete dataset
    return path


def _write_parquet(root: Path, rows: list[dict], fsync: bool) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - pyarrow is optional
        return
    cols: dict[str, list] = {"id": [], "index": [], "global_seed": [], "path": [], "sample_json_sha256": []}
    label_keys = [k for k in rows[0]["labels"] if k not in ("id", "index", "seed")] if rows else []
    for k in label_keys:
        cols[k] = []
    for r in rows:
        cols["id"].append(r["id"])
        cols["index"].append(r["index"])
        cols["global_seed"].append(r["seed"][0])
        cols["path"].append(r["path"])
        cols["sample_json_sha256"].append(r["sample_json_sha256"])
        for k in label_keys:
            cols[k].append(r["labels"].get(k))
    buf = io.BytesIO()
    pq.write_table(pa.table(cols), buf, compression="zstd")
    _write_atomic(root / "manifest.parquet", buf.getvalue(), fsync)


def read_manifest(root: str | os.PathLike) -> list[dict]:
    """The rows of ``root/manifest.jsonl`` (id, index, seed, path, sample_json_sha256, files, labels)."""
    p = Path(root) / "manifest.jsonl"
    if not p.is_file():
        raise CloudfitInputError("no manifest: the dataset is missing or its generation has not finished", file=str(p),
                                 fix="run cloudfit generate again with the same config and -o to finish it")
    rows = []
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        try:
            rows.append(json.loads(line))
        except ValueError:
            raise CloudfitInputError("manifest line is not JSON", file=str(p), key=f"line {n}") from None
    return rows


@contextlib.contextmanager
def _dataset_lock(root: Path) -> Iterator[None]:
    """Exclusive lock on the dataset directory: a second concurrent run fails at once."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fd = os.open(root, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CloudfitInputError("another cloudfit generate is writing this dataset", file=str(root),
                                     fix="wait for it to finish or use another -o directory") from None
        yield
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------------
# Runners
# --------------------------------------------------------------------------------------------------

_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _worker_init() -> None:
    """Pool worker start: one thread, and die with the coordinating process (Linux)."""
    for k in _THREAD_ENV:
        os.environ[k] = "1"
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover
            pass
    import torch

    torch.set_num_threads(1)


def _worker_render(config_dict: dict, global_seed: int, index: int) -> SampleFiles:
    return render_sample_files(config_dict, global_seed, index)


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    old = {k: os.environ.get(k) for k in _THREAD_ENV}
    for k in _THREAD_ENV:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_inprocess(cfg: DatasetConfig, todo: list[int]) -> Iterator[SampleFiles]:
    for i in todo:
        yield render_sample_files(cfg, cfg.dataset.seed, i)


def _run_pool(cfg: DatasetConfig, todo: list[int], workers: int) -> Iterator[SampleFiles]:
    import concurrent.futures as cf
    import multiprocessing as mp

    cfg_dict = cfg.to_dict()
    seed = cfg.dataset.seed
    with _single_thread_env():
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)
    try:
        pending: dict[cf.Future, int] = {}
        it = iter(todo)
        window = 2 * workers

        def top_up() -> None:
            while len(pending) < window:
                i = next(it, None)
                if i is None:
                    return
                with _single_thread_env():
                    pending[pool.submit(_worker_render, cfg_dict, seed, i)] = i

        top_up()
        while pending:
            done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                try:
                    yield fut.result()
                except cf.process.BrokenProcessPool as exc:
                    raise DatasetError(f"a worker process died while rendering sample {sample_id(i)} ({exc})") from None
                except CloudfitInputError:
                    raise
                except Exception as exc:
                    raise DatasetError(f"sample {sample_id(i)} failed: {type(exc).__name__}: {exc}") from exc
            top_up()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _ray_render(config_dict: dict, global_seed: int, index: int) -> SampleFiles:
    import torch

    torch.set_num_threads(1)
    return render_sample_files(config_dict, global_seed, index)


def _run_ray(cfg: DatasetConfig, todo: list[int], address: str, workers: int | None) -> Iterator[SampleFiles]:
    try:
        import ray
    except ImportError:
        raise CloudfitInputError("--ray needs Ray", key="--ray", fix='pip install "cloudfit[ray]"') from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "runtime_env": {"env_vars": {k: "1" for k in _THREAD_ENV}}}
        if address in ("local", ""):
            if workers:
                kwargs["num_cpus"] = workers
            ray.init(**kwargs)
        else:
            ray.init(address=address, **kwargs)
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(_ray_render)
        cfg_ref = ray.put(cfg.to_dict())
        window = max(2 * int(ray.cluster_resources().get("CPU", 1)), 2)
        it = iter(todo)
        pending: dict[Any, int] = {}

        def top_up() -> None:
            while len(pending) < window:
                i = next(it, None)
                if i is None:
                    return
                pending[task.remote(cfg_ref, cfg.dataset.seed, i)] = i

        top_up()
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as exc:
                    raise DatasetError(f"sample {sample_id(i)} failed on Ray: {type(exc).__name__}: {exc}") from exc
            top_up()
    finally:
        if started:
            ray.shutdown()


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


@dataclass
class GenerateReport:
    out_dir: Path
    num_samples: int
    already_done: int
    rendered: int
    seconds: float
    stage_seconds: dict[str, float]

    @property
    def samples_per_minute(self) -> float:
        return 60.0 * self.rendered / self.seconds if self.seconds > 0 else float("nan")


def generate(cfg: DatasetConfig, out_dir: str | os.PathLike, workers: int | None = None, ray_address: str | None = None,
             progress: bool = True, allow_code_change: bool = False,
             on_sample: Callable[[SampleFiles], None] | None = None) -> GenerateReport:
    """Make (or finish) the dataset of ``cfg`` in ``out_dir``: validate the output before rendering,
    render the missing samples with ``workers`` local processes (1: in this process) or on Ray
    (``ray_address`` "local" starts a local Ray), commit each atomically, then write the manifest.
    ``on_sample(sample)`` is called after each commit (e.g. for timing)."""
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise CloudfitInputError("invalid worker count", key="--workers", expected=">= 1", got=workers)
    n = cfg.dataset.num_samples
    # a dry draw of sample 0's scene description catches config/scene mismatches before rendering
    _probe_scene(cfg)
    root = prepare_output(out_dir, cfg, allow_code_change)
    with _dataset_lock(root):
        # temporary files of a run killed while writing the manifest or dataset.json are ours: remove
        for stale in list(root.glob(".manifest.jsonl.*.tmp")) + list(root.glob(".manifest.parquet.*.tmp")) \
                + list(root.glob(".dataset.json.*.tmp")):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
            _log.info(f"{root}: removed {stale.name}, left by an interrupted write")
        done = scan_samples(root, n, repair=True)
        todo = [i for i in range(n) if i not in done]
        if todo:  # the manifest exists only while the dataset is complete
            for name in ("manifest.jsonl", "manifest.parquet"):
                with contextlib.suppress(FileNotFoundError):
                    (root / name).unlink()
        _log.info(f"{root}: {len(done)} of {n} samples present, rendering {len(todo)}"
            + (f" on Ray ({ray_address})" if ray_address else f" with {workers} worker(s)" if todo else ""))
        t0 = time.perf_counter()
        stages: dict[str, float] = {}
        if todo:
            if ray_address:
                results: Iterable[SampleFiles] = _run_ray(cfg, todo, ray_address, workers)
            elif workers == 1 or len(todo) == 1:
                results = _run_inprocess(cfg, todo)
            else:
                results = _run_pool(cfg, todo, min(workers, len(todo)))
            bar = _progress(n, len(done), progress)
            mine = code_version()["source_sha256"]
            try:
                for s in results:
                    if s.code_sha256 != mine:
                        raise DatasetError(f"sample {s.id} was rendered by different cloudfit code ({s.code_sha256[:12]} vs "
                                           f"{mine[:12]} here); install the same version on every worker")
                    tc = time.perf_counter()
                    commit_sample(root, s, fsync=cfg.output.fsync)
                    s.timings["commit"] = time.perf_counter() - tc
                    for k, v in s.timings.items():
                        stages[k] = stages.get(k, 0.0) + v
                    bar.update(1)
                    if on_sample is not None:
                        on_sample(s)
            finally:
                bar.close()
        seconds = time.perf_counter() - t0
        missing = [i for i in range(n) if not (root / "samples" / sample_id(i) / "sample.json").is_file()]
        if missing:  # pragma: no cover - defensive
            raise DatasetError(f"{len(missing)} samples missing after the run (first {sample_id(missing[0])})")
        write_manifest(root, n, fsync=cfg.output.fsync)
        shutil.rmtree(root / ".tmp", ignore_errors=True)
    if todo:
        per = ", ".join(f"{k} {v / len(todo):.3f} s" for k, v in stages.items())
        _log.info(f"rendered {len(todo)} samples in {seconds:.1f} s ({60 * len(todo) / max(seconds, 1e-9):.1f} samples/min); "
            f"per sample (summed over workers): {per}")
    return GenerateReport(root, n, len(done), len(todo), seconds, stages)


def _progress(total: int, initial: int, enabled: bool):
    from cloudfit.logs import progress_bar

    return progress_bar(total, "generate", "sample", initial=initial, enabled=enabled)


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
        sec = getattr(cfg, section)
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            if isinstance(v, Dist) and v.kind != "fixed":
                for x in v.support():
                    variants.append({**base, f"{section}.{f.name}": x})
    for p in variants:
        parse_scene(scene_dict(cfg, p, ball, [0.0, -5.0, 1.5], [0.0, 0.0, 1.5]),
                    file=f"{cfg.source or 'config'} (the scenes it draws)")


# --------------------------------------------------------------------------------------------------
# Verification
# --------------------------------------------------------------------------------------------------


@dataclass
class VerifyReport:
    problems: list[str]
    samples: int
    files: int
    rerendered: list[int]
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify(out_dir: str | os.PathLike, rerender: int = 0, rerender_seed: int | None = None) -> VerifyReport:
    """Check a dataset: dataset.json, the manifest against ``samples/`` (no missing, extra or
    duplicate sample), every file's SHA-256 against sample.json and the manifest, and re-render
    ``rerender`` randomly chosen samples to prove their files are reproduced bit for bit."""
    root = Path(out_dir)
    problems: list[str] = []
    notes: list[str] = []
    meta = root / "dataset.json"
    if not meta.is_file():
        raise CloudfitInputError("not a cloudfit dataset (no dataset.json)", file=str(root))
    rec = json.loads(meta.read_text(encoding="utf-8"))
    cfg = parse_config(rec["config"], file=str(meta))
    n = cfg.dataset.num_samples
    try:
        rows = read_manifest(root)
    except CloudfitInputError as exc:
        return VerifyReport([str(exc)], 0, 0, [], notes)
    if [r.get("index") for r in rows] != list(range(n)):
        idx = [r.get("index") for r in rows]
        dup = sorted({i for i in idx if idx.count(i) > 1})
        miss = sorted(set(range(n)) - set(idx))
        problems.append(f"manifest: expected indices 0..{n - 1} in order, got {len(rows)} rows"
                        + (f", duplicates {dup[:5]}" if dup else "") + (f", missing {miss[:5]}" if miss else ""))
    present = {e.name for e in os.scandir(root / "samples")} if (root / "samples").is_dir() else set()
    extra = sorted(present - {sample_id(i) for i in range(n)})
    if extra:
        problems.append(f"samples/: {len(extra)} entries not in the manifest: {extra[:5]}")
    if (root / ".tmp").exists() and any((root / ".tmp").iterdir()):
        problems.append(".tmp/ holds unfinished samples (a run is in progress or was killed)")
    stale = sorted(p.name for p in root.glob(".*.tmp") if p.is_file())
    if stale:
        problems.append(f"interrupted writes left {stale[:5]} (a rerun of generate removes them)")
    nfiles = 0
    for r in rows:
        d = root / r["path"]
        sj = d / "sample.json"
        if not sj.is_file():
            problems.append(f"{r['path']}: missing sample.json")
            continue
        if _sha256_file(sj) != r["sample_json_sha256"]:
            problems.append(f"{r['path']}/sample.json: SHA-256 differs from the manifest")
        srec = json.loads(sj.read_text(encoding="utf-8"))
        listed = set(srec["files"])
        on_disk = {e.name for e in os.scandir(d)} - {"sample.json"}
        for name in sorted(on_disk - listed):
            problems.append(f"{r['path']}/{name}: file not listed in sample.json")
        for name, info in sorted(srec["files"].items()):
            f = d / name
            nfiles += 1
            if not f.is_file():
                problems.append(f"{r['path']}/{name}: missing")
            elif f.stat().st_size != info["bytes"] or _sha256_file(f) != info["sha256"]:
                problems.append(f"{r['path']}/{name}: SHA-256 differs from sample.json (corrupted or edited)")
            if r["files"].get(name) != info["sha256"]:
                problems.append(f"{r['path']}/{name}: SHA-256 in the manifest differs from sample.json")
        try:
            labels = json.loads((d / "labels.json").read_text(encoding="utf-8"))
            if labels != r["labels"]:
                problems.append(f"{r['path']}/labels.json: differs from the manifest")
        except (OSError, ValueError):
            pass
    chosen: list[int] = []
    if rerender > 0 and rows:
        rng = np.random.default_rng(rerender_seed)
        chosen = sorted(int(i) for i in rng.choice(len(rows), size=min(rerender, len(rows)), replace=False))
        code_differs = rec.get("code_version", {}).get("source_sha256") != code_version()["source_sha256"]
        if code_differs:
            notes.append("re-render: this code differs from the code that made the dataset (dataset.json "
                         "code_version), so re-rendered files need not match")
        for i in chosen:
            _log.info(f"re-rendering sample {sample_id(i)}")
            s = render_sample_files(cfg, cfg.dataset.seed, i)
            for name, data in sorted(s.files.items()):
                want = rows[i]["files"].get(name)
                if hashlib.sha256(data).hexdigest() != want:
                    why = " (the code changed since the dataset was made)" if code_differs else ""
                    problems.append(f"samples/{sample_id(i)}/{name}: re-rendered bytes differ{why}")
    return VerifyReport(problems, len(rows), nfiles, chosen, notes)


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def add_generate_arguments(p) -> None:
    p.add_argument("--config", metavar="DATA.toml", help="dataset config (default: the embedded small-scene config; "
                   "print it with --print-config)")
    p.add_argument("-o", "--output", metavar="DATASET", help="dataset directory (created; rerun the same command to resume)")
    p.add_argument("-n", "--num-samples", type=int, default=None, help="override dataset.num_samples")
    p.add_argument("--seed", type=int, default=None, help="override dataset.seed (the global seed)")
    p.add_argument("--workers", type=int, default=None, help=f"local worker processes (default: CPUs available, here {default_workers()}); "
                   "1 renders in this process")
    p.add_argument("--ray", metavar="ADDRESS", default=None, help="render on a Ray cluster: 'auto', 'ray://host:10001', "
                   "'host:6379', or 'local' to start one on this machine (pip install 'cloudfit[ray]')")
    p.add_argument("--verify", action="store_true", help="check the dataset in -o instead of generating: manifest, "
                   "every file's SHA-256, and --rerender random samples bit for bit")
    p.add_argument("--rerender", type=int, default=2, metavar="K", help="with --verify: samples to re-render (default 2)")
    p.add_argument("--allow-code-change", action="store_true", help="resume a dataset made by other code")
    p.add_argument("--print-config", action="store_true", help="print the embedded default config and exit; with --config "
                   "or --set, that config with every default filled in")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a config key, value in TOML syntax (repeatable), e.g. --set medium.g='[0.8, 0.9]'")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def generate_command(args) -> int:
    if args.print_config:
        if args.config or args.set:
            print(tomllib_dumps(load_config(args.config, sets=args.set).to_dict()), end="")
        else:
            print(DEFAULT_CONFIG_TOML, end="")
        return 0
    if not args.output:
        raise CloudfitInputError("no dataset directory", key="-o", expected="-o DATASET", got=None)
    if args.rerender < 0:
        raise CloudfitInputError("invalid value", key="--rerender", expected="K >= 0 samples to re-render", got=args.rerender)
    if args.verify:
        rep = verify(args.output, rerender=args.rerender)
        for note in rep.notes:
            print(f"NOTE {note}")
        for prob in rep.problems:
            print(f"FAIL {prob}")
        status = "OK" if rep.ok else f"{len(rep.problems)} problem(s)"
        rr = f", re-rendered {len(rep.rerendered)} bit-exact" if rep.ok and rep.rerendered else ""
        print(f"verified {rep.samples} samples, {rep.files} files{rr}: {status}")
        return 0 if rep.ok else 1
    from cloudfit.imageio import check_writable

    check_writable(Path(args.output) / "dataset.json", "dataset directory")
    overrides = {}
    if args.num_samples is not None:
        overrides["dataset.num_samples"] = args.num_samples
    if args.seed is not None:
        overrides["dataset.seed"] = args.seed
    cfg = load_config(args.config, overrides, sets=args.set)
    try:
        rep = generate(cfg, args.output, workers=args.workers, ray_address=args.ray, progress=not args.quiet,
                       allow_code_change=args.allow_code_change)
    except DatasetError as exc:
        print(f"cloudfit: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 1
    print(f"dataset {rep.out_dir}: {rep.num_samples} samples ({rep.rendered} rendered now, {rep.already_done} already there)")
    return 0


def tomllib_dumps(d: dict) -> str:
    import tomli_w

    return tomli_w.dumps(d)


if __name__ == "__main__":  # pragma: no cover
    print(config_markdown())
