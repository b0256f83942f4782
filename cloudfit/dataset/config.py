"""The dataset config: its sections (the schema: every key, default, unit, limits, doc), validation,
the embedded default config. docs/dataset.md's key tables are generated from the sections
(``python -m cloudfit.config_docs``)."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, model_validator

from cloudfit.config import RGB, Schema, apply_set, fail, key
from cloudfit.dataset.distributions import Dist, Drawn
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


class DatasetSection(Schema):
    section: ClassVar[str] = "dataset"

    seed: int = key(0, "global seed; sample i is drawn from numpy SeedSequence([seed, i])", ge=0)
    num_samples: int = key(16, "number of samples (ids 0 .. num_samples-1)", ge=1, le=100_000_000)
    name: str = key("cloudfit-synthetic", "free text stored in dataset.json")


class CloudSection(Schema):
    section: ClassVar[str] = "cloud"

    type: Annotated[Dist, Drawn(str, choices=_cloud_types)] = key(["cumulus", "towering_cumulus"], (
        "cloud type(s): cumulus, towering_cumulus, cumulonimbus"))
    n_balls: Annotated[Dist, Drawn(int, ge=1, le=100_000)] = key([50, 150], (
        "total metaballs (base + grown); >= the type's base balls (9, 15, 44)"))
    levels: Annotated[Dist, Drawn(int, ge=0, le=12)] = key(2, "fractal growth levels")
    flat_bottom: Annotated[Dist, Drawn(float, ge=0.0, le=1.0)] = key(0.9, "suppression of growth on downward faces (0..1)")
    mc_resolution: int = key(32, "marching-cubes voxels along the longest axis during growth", ge=8, le=512)
    resolution: int = key(48, "density voxels along the cloud's longest axis for rendering", ge=4, le=1024)
    density_scale: Annotated[Dist, Drawn(float, gt=0.0)] = key(1.0, "multiplies every ball's density")


class MediumDistSection(Schema):
    section: ClassVar[str] = "medium"

    extinction_scale: Annotated[Dist, Drawn(float, gt=0.0)] = key({"log_uniform": [20.0, 80.0]}, (
        "extinction per unit density"), unit="km^-1")
    albedo: Annotated[Dist, Drawn(float, ge=0.0, le=1.0)] = key([0.95, 1.0], "single-scattering albedo")
    g: Annotated[Dist, Drawn(float, gt=-1.0, lt=1.0)] = key([0.75, 0.9], "phase asymmetry (Cornette-Shanks g of the paper)")
    phase: Annotated[Dist, Drawn(str, choices=_phase_models)] = key("cornette_shanks", (
        "phase function model(s), see docs/scene-format.md"))
    rayleigh_fraction: Annotated[Dist, Drawn(float, ge=0.0, le=1.0)] = key(0.05, "weight of the Rayleigh lobe")


class SunDistSection(Schema):
    section: ClassVar[str] = "sun"

    elevation_deg: Annotated[Dist, Drawn(float, ge=-90.0, le=90.0)] = key([10.0, 70.0], "sun elevation above the horizon",
                                                                          unit="deg")
    azimuth_deg: Annotated[Dist, Drawn(float)] = key([0.0, 360.0], "sun azimuth, counter-clockwise from +x", unit="deg")
    intensity: Annotated[Dist, Drawn(float, ge=0.0)] = key(1.0, "multiplies irradiance (sky.model = constant)",
                                                           unit="x irradiance")
    irradiance: RGB = key([1.0, 1.0, 1.0], "RGB sun irradiance at intensity 1 (sky.model = constant)", unit="radiance x sr")


class SkyDistSection(Schema):
    section: ClassVar[str] = "sky"

    model: Annotated[Dist, Drawn(str, choices=("constant", "atmosphere"))] = key("constant", (
        "constant or atmosphere (Rayleigh + Mie)"))
    radiance: RGB = key([0.05, 0.08, 0.15], "constant sky radiance at brightness 1", unit="radiance")
    brightness: Annotated[Dist, Drawn(float, ge=0.0)] = key([0.5, 1.5], "multiplies the constant sky radiance",
                                                            unit="x radiance")
    altitude_km: Annotated[Dist, Drawn(float, ge=-0.4, le=50.0)] = key(0.0, "altitude of z = 0 (sky.model = atmosphere)",
                                                                       unit="km")
    ground_albedo: Annotated[Dist, Drawn(float, ge=0.0, le=1.0)] = key(0.1, "grey ground albedo (sky.model = atmosphere)")


class CameraDistSection(Schema):
    section: ClassVar[str] = "camera"

    azimuth_deg: Annotated[Dist, Drawn(float)] = key([0.0, 360.0], "direction from the cloud centre to the eye, ccw from +x",
                                                     unit="deg")
    elevation_deg: Annotated[Dist, Drawn(float, ge=-89.0, le=89.0)] = key([-10.0, 15.0], (
        "eye elevation seen from the cloud centre"), unit="deg")
    fill: Annotated[Dist, Drawn(float, ge=0.05, le=1.5)] = key([0.6, 0.95], (
        "share of the vertical field of view the cloud's bounding sphere fills"))
    fov_deg: Annotated[Dist, Drawn(float, ge=1.0, le=120.0)] = key(40.0, "vertical field of view", unit="deg")
    width: int = key(64, "image width", unit="px", ge=8, le=4096)
    height: int = key(64, "image height", unit="px", ge=8, le=4096)
    min_height_km: float = key(0.05, "eyes below this height are raised to it", unit="km")


class RenderDistSection(Schema):
    section: ClassVar[str] = "render"

    multiple_scattering: Annotated[Dist, Drawn(str, choices=_ms_methods)] = key("diffusion", (
        "method(s) for orders >= 2 (docs/scene-format.md)"))
    step_voxels: float = key(0.5, "ray-march step in voxel edges", gt=0.0)
    sky_elements: Literal[0, 6, 14, 18, 26] = key(0, "sky elements for sky light on the cloud (0 = off; 6, 14, 18, 26)")
    max_order: int = key(3, "highest order of the reference pattern", ge=1, le=64)
    pattern_size: int = key(11, "reference pattern sample space in voxels", ge=3, le=41)
    pattern_ratio: float = key(0.8, "kept share of the pattern's paths", gt=0.0, le=1.0)
    ms_downsample: int = key(2, "multiple scattering on a grid this many times coarser", ge=1, le=8)
    aerial_perspective: bool = key(True, "air between cloud and eye (sky.model = atmosphere)")
    dtype: Literal["float32", "float64"] = key("float32", "tensor precision")


class OutputDistSection(Schema):
    section: ClassVar[str] = "output"

    png: bool = key(True, "write image.png (sRGB preview) and mask.png")
    exposure: float = key(1.0, "PNG exposure (2^exposure x linear), the same for every sample", unit="stops")
    auto_exposure: bool = key(False, "per-image automatic PNG exposure instead (stored as label png_exposure)")
    aovs: bool = key(True, "write depth, mask and per-order radiance layers into image.exr")
    mask_alpha: float = key(0.05, "cloud mask = alpha > mask_alpha", gt=0.0, lt=1.0)
    fsync: bool = key(True, "fsync each sample before it is renamed into place (power-loss safety)")


class DatasetFile(Schema):
    """A whole dataset config (its JSON schema: ``DatasetFile.model_json_schema()``); every section is optional."""

    of_sections: ClassVar[bool] = True

    dataset: DatasetSection = key({}, "the dataset")
    cloud: CloudSection = key({}, "the clouds")
    medium: MediumDistSection = key({}, "their optical properties")
    sun: SunDistSection = key({}, "the sun")
    sky: SkyDistSection = key({}, "the sky")
    camera: CameraDistSection = key({}, "the camera")
    render: RenderDistSection = key({}, "render settings")
    output: OutputDistSection = key({}, "what each sample writes")

    @model_validator(mode="after")
    def _possible(self) -> "DatasetFile":
        """Combinations no sample could satisfy (e.g. fewer balls than a cloud type's base balls)."""
        from cloudfit.modelling import CLOUD_TYPES

        types = self.cloud.type.support()
        need = max(CLOUD_TYPES[t].n_base for t in types)
        if min(self.cloud.n_balls.support()) < need:
            worst = max(types, key=lambda t: CLOUD_TYPES[t].n_base)
            raise fail("impossible range", key="cloud.n_balls", got=self.cloud.n_balls.to_toml(),
                       expected=f"at least {need} balls (the base balls of {worst!r})",
                       fix=f"raise the lower bound to >= {need} or drop {worst!r} from cloud.type")
        fov_hi, fill_hi = max(self.camera.fov_deg.support()), max(self.camera.fill.support())
        if fov_hi * fill_hi >= 179.0:
            raise fail("impossible range", key="camera.fill", expected="fov_deg x fill < 179 deg", got=[fov_hi, fill_hi])
        return self


SECTIONS: dict[str, type[Schema]] = {
    "dataset": DatasetSection,
    "cloud": CloudSection,
    "medium": MediumDistSection,
    "sun": SunDistSection,
    "sky": SkyDistSection,
    "camera": CameraDistSection,
    "render": RenderDistSection,
    "output": OutputDistSection,
}


def drawn_keys(sec: BaseModel) -> Iterator[tuple[str, Dist, Drawn]]:
    """(key, distribution, its schema) of every drawn key of a section."""
    for name, info in type(sec).model_fields.items():
        drawn = next((m for m in info.metadata if isinstance(m, Drawn)), None)
        if drawn is not None:
            yield name, getattr(sec, name), drawn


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
        return {name: getattr(self, name).model_dump(exclude_none=True) for name in SECTIONS}


def parse_config(data: dict, file: str | None = None) -> DatasetConfig:
    """Validate a dataset config dictionary: unknown sections/keys, types, ranges, impossible
    combinations (e.g. fewer balls than a cloud type's base balls) all raise ``CloudfitInputError``."""
    if not isinstance(data, dict):
        raise CloudfitInputError("a dataset config must be a table of sections", file=file)
    cfg: DatasetFile = DatasetFile.load(data, file=file)
    return DatasetConfig(**{name: getattr(cfg, name) for name in SECTIONS}, source=file)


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
    """The key tables of docs/dataset.md (``cloudfit.config_docs``)."""
    from cloudfit.config_docs import dataset_tables

    return dataset_tables()
