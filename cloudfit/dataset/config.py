"""The dataset config: its sections (every key, default, unit, doc), validation, the embedded
default config and the key tables of docs/dataset.md."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cloudfit.config import apply_set, parse_section, section_doc, spec
from cloudfit.dataset.distributions import Dist, _parse_dist, dist
from cloudfit.errors import CloudfitInputError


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
    type: Dist = dist("str", ["cumulus", "towering_cumulus"], choices=None, doc=(
        "cloud type(s): cumulus, towering_cumulus, cumulonimbus"))
    n_balls: Dist = dist("int", [50, 150], min=1, max=100_000, doc=(
        "total metaballs (base + grown); >= the type's base balls (9, 15, 44)"))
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
    irradiance: list = spec("rgb", [1.0, 1.0, 1.0], min=0.0, unit="radiance x sr", doc=(
        "RGB sun irradiance at intensity 1 (sky.model = constant)"))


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
    elevation_deg: Dist = dist("float", [-10.0, 15.0], min=-89.0, max=89.0, unit="deg", doc=(
        "eye elevation seen from the cloud centre"))
    fill: Dist = dist("float", [0.6, 0.95], min=0.05, max=1.5, doc=(
        "share of the vertical field of view the cloud's bounding sphere fills"))
    fov_deg: Dist = dist("float", 40.0, min=1.0, max=120.0, unit="deg", doc="vertical field of view")
    width: int = spec("int", 64, min=8, max=4096, unit="px", doc="image width")
    height: int = spec("int", 64, min=8, max=4096, unit="px", doc="image height")
    min_height_km: float = spec("float", 0.05, unit="km", doc="eyes below this height are raised to it")


@dataclass
class RenderDistSection:
    multiple_scattering: Dist = dist("str", "diffusion", doc=(
        "none, reference_pattern, diffusion, reference_pattern+diffusion, auto"))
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
            raise CloudfitInputError("invalid value", file=file, key=where, expected="one of " + ", ".join(map(repr, allowed)),
                                     got=v)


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
