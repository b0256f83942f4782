"""Scene files (TOML): parsing with strict validation, and building the forward model's tensors.

The sections below are the scene's schema (``cloudfit.config.Schema``, pydantic): every key, its
type, default, unit, limits and doc. docs/scene-format.md's key tables are generated from them
(``python -m cloudfit.config_docs``) and ``SceneFile.model_json_schema()`` is their JSON schema."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Union, cast

import numpy as np
import torch
from pydantic import AfterValidator, Discriminator, Tag, model_validator

from cloudfit.config import RGB, FilePath, Point, Schema, Vec3, fail, key
from cloudfit.errors import CloudfitInputError
from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec, Shape3
from forward.lights import ConstantSky, Medium, Sun, direction_from_angles
from forward.metaballs import grid_spec_for_metaballs, ray_metaball_hull, voxelize_metaballs
from forward.phase import PHASE_MODELS
from forward.render import FIRST_ORDER_METHODS, MULTIPLE_SCATTERING_METHODS, RenderSettings

if TYPE_CHECKING:
    PhaseModel = str
    MultipleScattering = str
    FirstOrder = str
else:  # the choices are the forward model's own lists
    PhaseModel = Literal[PHASE_MODELS]
    MultipleScattering = Literal[MULTIPLE_SCATTERING_METHODS]
    FirstOrder = Literal[FIRST_ORDER_METHODS]


class Ball(Schema):
    """One inline metaball (``[density] metaballs = [{centre, radius, density}, ...]``); also
    readable as a dict (``ball["radius"]``)."""

    centre: Point = key(..., "ball centre", unit="km")
    radius: float = key(..., "ball radius", unit="km", gt=0.0, le=1e6)
    density: float = key(..., "density at the centre (before density_scale)", ge=0.0, le=1e6)

    def __getitem__(self, name: str) -> Any:
        return getattr(self, name)


class DensitySection(Schema):
    section: ClassVar[str] = "density"

    metaballs: list[Ball] | None = key(None, "inline balls: [{centre = [x, y, z], radius = r, density = d}, ...]")
    metaballs_file: FilePath | None = key(None, (
        ".npz (centres, radii, densities) or .toml with [[metaballs]]; relative to the scene file"))
    grid_file: FilePath | None = key(None, (
        ".npz (density, lower, upper), .npy (nx, ny, nz) with grid_lower/grid_upper, .vol (Mitsuba) or .nc (netCDF, CF "
        "coordinates in km or m; the only 3-D variable)"))
    grid_lower: Vec3 | None = key(None, "lower corner of a .npy grid", unit="km")
    grid_upper: Vec3 | None = key(None, "upper corner of a .npy grid", unit="km")
    resolution: int = key(96, "voxels along the longest axis when voxelising metaballs", ge=4, le=1024)
    margin_voxels: float = key(1.0, "empty voxels around the balls", ge=0.0, le=64.0)
    density_scale: float = key(1.0, "multiplies every density", ge=0.0, le=1e6)

    @model_validator(mode="after")
    def _one_source(self) -> "DensitySection":
        given = [k for k in ("metaballs", "metaballs_file", "grid_file") if getattr(self, k) is not None]
        if len(given) != 1:
            raise fail("give exactly one density source", expected="one of metaballs, metaballs_file, grid_file",
                       got=given or None)
        return self


class MediumSection(Schema):
    section: ClassVar[str] = "medium"

    extinction_scale: float = key(..., "extinction per unit density (clouds: 10-300; above 1e6 float32 renders overflow)",
                                  unit="km^-1", gt=0.0, le=1e6)
    albedo: float = key(0.99, "single-scattering albedo", ge=0.0, le=1.0)
    phase: PhaseModel = key("cornette_shanks", "phase function of the cloud particles")
    g: float = key(0.85, "asymmetry parameter (CS: the paper's g, not the mean cosine)", gt=-1.0, lt=1.0)
    rayleigh_fraction: float = key(0.05, "weight of the Rayleigh lobe (paper: 5 %)", ge=0.0, le=1.0)


class SunSection(Schema):
    section: ClassVar[str] = "sun"

    elevation_deg: float | None = key(None, "sun elevation above the horizon", unit="deg", ge=-90.0, le=90.0)
    azimuth_deg: float | None = key(None, "counter-clockwise from +x towards +y", unit="deg")
    direction: Vec3 | None = key(None, "unit vector towards the sun (instead of elevation/azimuth)")
    irradiance: RGB = key([1.0, 1.0, 1.0], "RGB irradiance normal to the beam at the cloud (atmosphere off)",
                          unit="radiance x sr")

    @model_validator(mode="after")
    def _one_position(self) -> "SunSection":
        if self.direction is None and (self.elevation_deg is None or self.azimuth_deg is None):
            raise fail("missing sun position", expected="elevation_deg and azimuth_deg, or direction", got=None)
        if self.direction is not None and (self.elevation_deg is not None or self.azimuth_deg is not None):
            raise fail("give the sun either as direction or as elevation_deg + azimuth_deg, not both",
                       expected="one of the two", got="both", key="direction")
        if self.direction is not None and math.sqrt(sum(x * x for x in self.direction)) < 1e-9:
            raise fail("zero vector", expected="a non-zero vector", got=self.direction, key="direction")
        return self


class SkySection(Schema):
    section: ClassVar[str] = "sky"

    model: Literal["constant", "atmosphere"] = key("constant", "constant radiance, or the Rayleigh+Mie atmosphere")
    radiance: RGB = key([0.05, 0.08, 0.15], "constant sky radiance (model = constant)", unit="radiance")
    ground_radiance: RGB | None = key(None, "radiance from below the horizon (model = constant); default = radiance",
                                      unit="radiance")
    altitude_km: float = key(0.0, "altitude of the scene's z = 0 above sea level (model = atmosphere)", unit="km",
                             ge=-0.4, le=50.0)
    ground_albedo: float = key(0.1, "Lambertian ground albedo, grey (model = atmosphere)", ge=0.0, le=1.0)
    sun_scale: float = key(1.0, "multiplies the atmosphere's sun and sky (model = atmosphere)", ge=0.0)


class CameraSection(Schema):
    section: ClassVar[str] = "camera"

    position: Point = key(..., "eye position", unit="km")
    look_at: Point = key(..., "point the camera looks at", unit="km")
    up: Point = key([0.0, 0.0, 1.0], "up vector (not parallel to the view)")
    fov_deg: float = key(40.0, "vertical field of view", unit="deg", gt=0.0, le=179.0)
    width: int = key(128, "image width", unit="px", ge=1, le=16384)
    height: int = key(128, "image height", unit="px", ge=1, le=16384)

    @model_validator(mode="after")
    def _a_view(self) -> "CameraSection":
        if math.dist(self.position, self.look_at) < 1e-9:
            raise fail("camera position equals look_at", expected="a point different from camera.position",
                       got=self.look_at, key="look_at")
        fwd = np.subtract(self.look_at, self.position)
        if np.linalg.norm(np.cross(fwd, self.up)) < 1e-9 * np.linalg.norm(fwd) * max(np.linalg.norm(self.up), 1e-30):
            raise fail("camera up is parallel to the view direction", expected="a vector not parallel to look_at - position",
                       got=self.up, key="up")
        return self


class RenderSection(Schema):
    section: ClassVar[str] = "render"

    step_voxels: float = key(0.5, "ray-march step in voxel edges", gt=0.0)
    multiple_scattering: MultipleScattering = key("none", "method for orders >= 2")
    tolerance: float = key(0.05, (
        "multiple_scattering = auto: the per-pixel relative error target; auto picks the cheapest method and angular "
        "resolution whose estimated error meets it (forward/auto.py)"), gt=0.0, lt=1.0)
    sky_elements: Literal[0, 6, 14, 18, 26] = key(0, "K sky elements for sky light on the cloud (0 = off; 6, 14, 18, 26)")
    sky_view_grid: int = key(16, (
        "the sky light's phase towards the eye on an n x n grid of view directions interpolated per pixel (1 = the camera's "
        "central ray for every pixel, as the paper)"), ge=1, le=64)
    max_order: int = key(3, "highest scattering order of the reference pattern", ge=1, le=64)
    pattern_size: int = key(11, "edge of the sample space in voxels (paper: up to 30)", ge=3, le=41)
    pattern_ratio: float = key(0.8, "cumulative contribution ratio r of kept paths", gt=0.0, le=1.0)
    pattern_paths: int | None = key(None, "n1: paths drawn at random from the kept n2 (unset = all)", ge=1)
    pattern_seed: int = key(0, "seed of the stochastic path selection")
    ms_downsample: int = key(2, "multiple scattering computed on a grid this many times coarser", ge=1, le=8)
    aerial_perspective: bool = key(True, "air between cloud and eye (model = atmosphere)")
    ordinates_n: int = key(4, (
        "multiple_scattering = discrete_ordinates: angular resolution n (n cosines x 2n azimuths, spherical harmonics to "
        "degree n - 1, delta-M at degree n)"), ge=2, le=16)
    ordinates_tol: float = key(1e-3, "discrete_ordinates: relative residual of the GMRES solve", gt=0.0, le=1.0)
    ordinates_interpolation: Literal["quadratic", "linear"] = key("quadratic", (
        "discrete_ordinates: how each sweep reads the upwind plane (quadratic: second order laterally; linear: bilinear, "
        "numerically diffusive)"))
    first_order: FirstOrder = key("exact", (
        "single scattering of sunlight: exact at any voxel optical depth (line integrals where voxels are thick) or the plain "
        "midpoint march (faster, 11-85 % low at sigma h 0.5-4 per voxel)"))
    sun_near_voxels: float = key(8.0, (
        "first_order = exact: voxel edges of the sun path integrated exactly before the interpolated rest"), gt=0.0, le=64.0)
    dtype: Literal["float32", "float64"] = key("float32", "tensor precision")
    device: Literal["auto", "cpu", "cuda"] = key("auto", "auto = cuda when present")


class OutputSection(Schema):
    section: ClassVar[str] = "output"

    exposure: float | None = key(None, "PNG preview exposure; default: automatic", unit="stops", ge=-60.0, le=60.0)
    aovs: bool = key(True, "write alpha, depth and per-component layers into the EXR")


def _view_form(value: Any) -> str:
    return "array" if isinstance(value, list) else "table"


def _some_views(views: list[CameraSection]) -> list[CameraSection]:
    if not views:
        raise fail("an empty camera array", expected="a [camera] table or one [[camera]] table per view", got=[])
    return views


# one [camera] table, or one [[camera]] table per view (errors then name camera[i].key)
Cameras = Annotated[Union[Annotated[CameraSection, Tag("table")],
                          Annotated[list[CameraSection], AfterValidator(_some_views), Tag("array")]],
                    Discriminator(_view_form)]


class SceneFile(Schema):
    """A whole scene file: its sections (the JSON schema of a scene is ``SceneFile.model_json_schema()``)."""

    of_sections: ClassVar[bool] = True

    density: DensitySection = key(..., "where the density comes from")
    medium: MediumSection = key(..., "the cloud's optical properties")
    sun: SunSection = key(..., "the sun")
    sky: SkySection = key({}, "the sky")
    camera: Cameras = key(..., "the camera, or one [[camera]] table per view")
    render: RenderSection = key({}, "how to render")
    output: OutputSection = key({}, "what to write")


SECTIONS: dict[str, type[Schema]] = {
    "density": DensitySection,
    "medium": MediumSection,
    "sun": SunSection,
    "sky": SkySection,
    "camera": CameraSection,
    "render": RenderSection,
    "output": OutputSection,
}
REQUIRED_SECTIONS = tuple(name for name, f in SceneFile.model_fields.items() if f.is_required())


@dataclass
class SceneConfig:
    density: DensitySection
    medium: MediumSection
    sun: SunSection
    sky: SkySection
    camera: CameraSection
    render: RenderSection
    output: OutputSection
    base_dir: Path = Path(".")
    source: str | None = None
    cameras: list | None = None  # every view of a [[camera]] array (``camera`` is the first); None = [camera]

    def __post_init__(self):
        if self.cameras is None:
            self.cameras = [self.camera]

    @property
    def _views(self) -> list:
        assert self.cameras is not None  # set by __post_init__
        return self.cameras

    @property
    def num_views(self) -> int:
        return len(self._views)

    def view(self, index: int) -> "SceneConfig":
        """The same scene seen by camera ``index`` alone (a one-view SceneConfig)."""
        cameras = self._views
        if not 0 <= index < len(cameras):
            raise CloudfitInputError("no such view", file=self.source, key="camera",
                                     expected=f"a view index 0..{len(cameras) - 1}", got=index)
        return dataclasses.replace(self, camera=cameras[index], cameras=[cameras[index]])

    def to_dict(self) -> dict:
        out: dict[str, Any] = {name: getattr(self, name).model_dump(exclude_none=True) for name in SECTIONS}
        if len(self._views) > 1:
            out["camera"] = [c.model_dump(exclude_none=True) for c in self._views]
        return out


def parse_scene(data: dict, file: str | None = None, base_dir: Path | None = None) -> SceneConfig:
    """Validate a scene dictionary (as loaded from TOML)."""
    if not isinstance(data, dict):
        raise CloudfitInputError("a scene must be a table of sections", file=file)
    scene: SceneFile = SceneFile.load(data, file=file)
    cameras = list(scene.camera) if isinstance(scene.camera, list) else None
    camera = cameras[0] if cameras else cast(CameraSection, scene.camera)
    return SceneConfig(density=scene.density, medium=scene.medium, sun=scene.sun, sky=scene.sky, camera=camera,
                       render=scene.render, output=scene.output, base_dir=base_dir or Path("."), source=file,
                       cameras=cameras)


def load_scene(path: str | Path) -> SceneConfig:
    """Read and validate a scene TOML file."""
    p = Path(path)
    if not p.is_file():
        raise CloudfitInputError("scene file not found", file=str(p), fix="check the path")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CloudfitInputError("not a UTF-8 text file (a TOML file was expected)", file=str(p),
                                 fix="pass the scene TOML here, not an image or a grid") from None
    except tomllib.TOMLDecodeError as exc:
        raise CloudfitInputError(f"not valid TOML ({exc})", file=str(p)) from None
    return parse_scene(data, file=str(p), base_dir=p.parent)


@dataclass
class SceneTensors:
    """Everything ``forward.render.render`` needs, as tensors."""

    density: DensityGrid
    medium: Medium
    sun: Sun
    sky: Any
    camera: PinholeCamera
    settings: RenderSettings
    metaballs: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def ray_hull(self):
        if self.metaballs is None:
            return None
        o, d = self.camera.generate_rays()
        return ray_metaball_hull(o.reshape(-1, 3), d.reshape(-1, 3), self.metaballs[0], self.metaballs[1])


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CloudfitInputError("CUDA requested but not available", key="render.device", expected="'cpu' or 'auto'", got=name)
    return torch.device(name)


def load_metaball_arrays(cfg: SceneConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    d = cfg.density
    if d.metaballs is not None:
        c = np.array([b.centre for b in d.metaballs], dtype=np.float64).reshape(-1, 3)
        r = np.array([b.radius for b in d.metaballs], dtype=np.float64)
        s = np.array([b.density for b in d.metaballs], dtype=np.float64)
        return c, r, s
    if d.metaballs_file is not None:
        from cloudfit.gridio import load_metaballs

        path = cfg.base_dir / d.metaballs_file
        try:
            balls = load_metaballs(path)
        except CloudfitInputError:
            raise
        except (OSError, ValueError) as exc:
            raise CloudfitInputError(f"cannot use the metaball file ({exc})", file=cfg.source, key="density.metaballs_file",
                                     fix=f"check {path}") from None
        return np.asarray(balls.centres), np.asarray(balls.radii), np.asarray(balls.densities)
    return None


def build_scene(cfg: SceneConfig, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> SceneTensors:
    """Turn a validated config into tensors: voxelise the metaballs (or load the grid), etc."""
    device = torch.device(device) if device is not None else resolve_device(cfg.render.device)
    dtype = dtype or {"float32": torch.float32, "float64": torch.float64}[cfg.render.dtype]

    def t(x):
        return torch.tensor(x, dtype=dtype, device=device)

    balls = load_metaball_arrays(cfg)
    metaballs = None
    if balls is not None:
        centres, radii, dens = (t(a) for a in balls)
        if centres.shape[0] == 0:
            raise CloudfitInputError("no metaballs", file=cfg.source, key="density", expected="at least one ball", got=0)
        dens = dens * cfg.density.density_scale
        gspec = grid_spec_for_metaballs(centres, radii, cfg.density.resolution, cfg.density.margin_voxels)
        grid = DensityGrid(voxelize_metaballs(centres, radii, dens, gspec), gspec)
        metaballs = (centres, radii, dens)
    else:
        from cloudfit.gridio import load_density_grid

        assert cfg.density.grid_file is not None  # parse_scene: metaballs, a metaballs file or a grid file
        path = cfg.base_dir / cfg.density.grid_file
        try:
            values, lower, upper = load_density_grid(path, cfg.density.grid_lower, cfg.density.grid_upper)
        except CloudfitInputError:
            raise
        except (OSError, ValueError) as exc:
            raise CloudfitInputError(f"cannot use the density grid ({exc})", file=cfg.source, key="density.grid_file",
                                     fix=f"check {path}") from None
        if float(np.min(values)) < 0.0:
            bad = tuple(int(i) for i in np.unravel_index(int(np.argmin(values)), values.shape))
            raise CloudfitInputError("negative density", file=str(path), key="density.grid_file",
                                     expected="densities >= 0", got=f"{float(values[bad]):.4g} at index {bad}",
                                     fix="clip the grid at 0 before saving")
        gspec = GridSpec(lower, upper, cast(Shape3, tuple(values.shape)))  # load_density_grid's bounds are floats
        grid = DensityGrid(t(values) * cfg.density.density_scale, gspec)

    m = cfg.medium
    medium = Medium(t(m.extinction_scale), t(m.albedo), t(m.g), m.phase, t(m.rayleigh_fraction))
    s = cfg.sun
    if s.direction is not None:
        sun_dir = t(s.direction)
        sun_dir = sun_dir / sun_dir.norm()
    else:
        assert s.elevation_deg is not None and s.azimuth_deg is not None  # checked by parse_scene
        sun_dir = direction_from_angles(t(s.elevation_deg), t(math.fmod(s.azimuth_deg, 360.0)))
    sky_cfg = cfg.sky
    if sky_cfg.model == "constant":
        sky = ConstantSky(t(sky_cfg.radiance), None if sky_cfg.ground_radiance is None else t(sky_cfg.ground_radiance))
        sun = Sun(sun_dir, t(s.irradiance))
    else:
        sky = atmosphere_sky(sun_dir, grid.spec, sky_cfg.altitude_km, sky_cfg.ground_albedo, sky_cfg.sun_scale)
        sun = Sun(sun_dir, sky.sun_irradiance())
    c = cfg.camera
    camera = PinholeCamera(t(c.position), t(c.look_at), t(c.up), c.fov_deg, c.width, c.height)
    # every [render] key that RenderSettings has (dtype and device are build_scene's own)
    known = RenderSettings.__dataclass_fields__
    settings = RenderSettings(**{k: v for k, v in cfg.render.model_dump().items() if k in known})
    return SceneTensors(grid, medium, sun, sky, camera, settings, metaballs)


class ScaledSky:
    """An atmosphere sky whose sun and sky are both multiplied by ``scale`` (exposure-like)."""

    def __init__(self, sky, scale: float):
        self.sky, self.scale = sky, float(scale)
        self.sun_direction = sky.sun_direction

    def radiance(self, directions):
        return self.scale * self.sky.radiance(directions)

    def sun_irradiance(self):
        return self.scale * self.sky.sun_irradiance()

    def aerial_perspective(self, eye, directions, distances_km):
        t, inscatter = self.sky.aerial_perspective(eye, directions, distances_km)
        return t, self.scale * inscatter


def atmosphere_sky(sun_direction, spec: GridSpec, altitude_km: float, ground_albedo, scale: float = 1.0):
    """The Rayleigh + Mie sky seen from the cloud's centre, the scene's z = 0 lying at ``altitude_km``."""
    import dataclasses as _dc

    from forward.atmosphere import AtmosphereSky, default_atmosphere

    atmosphere = default_atmosphere()
    if atmosphere.altitude_offset_km != altitude_km:
        atmosphere = _dc.replace(atmosphere, altitude_offset_km=float(altitude_km))
    cloud_z = 0.5 * (spec.lower[2] + spec.upper[2])
    albedo = torch.as_tensor(float(ground_albedo), dtype=sun_direction.dtype, device=sun_direction.device)
    sky = AtmosphereSky(sun_direction, altitude_km=cloud_z + altitude_km, ground_albedo=albedo, atmosphere=atmosphere)
    return sky if scale == 1.0 else ScaledSky(sky, scale)
