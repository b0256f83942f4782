"""Scene files (TOML): parsing with strict validation, and building the forward model's tensors.

Every key, its unit and default is listed in docs/scene-format.md (generated from the dataclasses
below by ``python -m cloudfit.scene --doc``)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from cloudfit.config import parse_section, section_doc, spec
from cloudfit.errors import CloudfitInputError
from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec, Shape3
from forward.lights import ConstantSky, Medium, Sun, direction_from_angles
from forward.metaballs import grid_spec_for_metaballs, ray_metaball_hull, voxelize_metaballs
from forward.phase import PHASE_MODELS
from forward.render import FIRST_ORDER_METHODS, MULTIPLE_SCATTERING_METHODS, RenderSettings


@dataclass
class DensitySection:
    metaballs: list | None = spec("list", None, doc="inline balls: [{centre = [x, y, z], radius = r, density = d}, ...]")
    metaballs_file: str | None = spec("path", None, doc=(
        ".npz (centres, radii, densities) or .toml with [[metaballs]]; relative to the scene file"))
    grid_file: str | None = spec("path", None, doc=(
        ".npz (density, lower, upper), .npy (nx, ny, nz) with grid_lower/grid_upper, .vol (Mitsuba) or .nc (netCDF, CF "
        "coordinates in km or m; the only 3-D variable)"))
    grid_lower: list | None = spec("vec3", None, unit="km", doc="lower corner of a .npy grid")
    grid_upper: list | None = spec("vec3", None, unit="km", doc="upper corner of a .npy grid")
    resolution: int = spec("int", 96, min=4, max=1024, doc="voxels along the longest axis when voxelising metaballs")
    margin_voxels: float = spec("float", 1.0, min=0.0, max=64.0, doc="empty voxels around the balls")
    density_scale: float = spec("float", 1.0, min=0.0, max=1e6, doc="multiplies every density")


@dataclass
class MediumSection:
    extinction_scale: float = spec("float", min=0.0, min_exclusive=True, max=1e6, unit="km^-1", doc=(
        "extinction per unit density (clouds: 10-300; above 1e6 float32 renders overflow)"))
    albedo: float = spec("float", 0.99, min=0.0, max=1.0, doc="single-scattering albedo")
    phase: str = spec("str", "cornette_shanks", choices=PHASE_MODELS, doc="phase function of the cloud particles")
    g: float = spec("float", 0.85, min=-1.0, max=1.0, min_exclusive=True, max_exclusive=True, doc=(
        "asymmetry parameter (CS: the paper's g, not the mean cosine)"))
    rayleigh_fraction: float = spec("float", 0.05, min=0.0, max=1.0, doc="weight of the Rayleigh lobe (paper: 5 %)")


@dataclass
class SunSection:
    elevation_deg: float | None = spec("float", None, min=-90.0, max=90.0, unit="deg", doc="sun elevation above the horizon")
    azimuth_deg: float | None = spec("float", None, unit="deg", doc="counter-clockwise from +x towards +y")
    direction: list | None = spec("vec3", None, doc="unit vector towards the sun (instead of elevation/azimuth)")
    irradiance: list = spec("rgb", [1.0, 1.0, 1.0], min=0.0, max=1e30, unit="radiance x sr", doc=(
        "RGB irradiance normal to the beam at the cloud (atmosphere off)"))


@dataclass
class SkySection:
    model: str = spec("str", "constant", choices=("constant", "atmosphere"), doc=(
        "constant radiance, or the Rayleigh+Mie atmosphere"))
    radiance: list = spec("rgb", [0.05, 0.08, 0.15], min=0.0, max=1e30, unit="radiance", doc=(
        "constant sky radiance (model = constant)"))
    ground_radiance: list | None = spec("rgb", None, min=0.0, max=1e30, unit="radiance", doc=(
        "radiance from below the horizon (model = constant); default = radiance"))
    altitude_km: float = spec("float", 0.0, min=-0.4, max=50.0, unit="km", doc=(
        "altitude of the scene's z = 0 above sea level (model = atmosphere)"))
    ground_albedo: float = spec("float", 0.1, min=0.0, max=1.0, doc="Lambertian ground albedo, grey (model = atmosphere)")
    sun_scale: float = spec("float", 1.0, min=0.0, doc="multiplies the atmosphere's sun and sky (model = atmosphere)")


@dataclass
class CameraSection:
    position: list = spec("vec3", min=-1e6, max=1e6, unit="km", doc="eye position")
    look_at: list = spec("vec3", min=-1e6, max=1e6, unit="km", doc="point the camera looks at")
    up: list = spec("vec3", [0.0, 0.0, 1.0], min=-1e6, max=1e6, doc="up vector (not parallel to the view)")
    fov_deg: float = spec("float", 40.0, min=0.0, max=179.0, min_exclusive=True, unit="deg", doc="vertical field of view")
    width: int = spec("int", 128, min=1, max=16384, unit="px", doc="image width")
    height: int = spec("int", 128, min=1, max=16384, unit="px", doc="image height")


@dataclass
class RenderSection:
    step_voxels: float = spec("float", 0.5, min=0.0, min_exclusive=True, doc="ray-march step in voxel edges")
    multiple_scattering: str = spec("str", "none", choices=MULTIPLE_SCATTERING_METHODS, doc="method for orders >= 2")
    sky_elements: int = spec("int", 0, choices=(0, 6, 14, 18, 26), doc=(
        "K sky elements for sky light on the cloud (0 = off; 6, 14, 18, 26)"))
    sky_view_grid: int = spec("int", 16, min=1, max=64, doc=(
        "the sky light's phase towards the eye on an n x n grid of view directions interpolated per pixel (1 = the camera's "
        "central ray for every pixel, as the paper)"))
    max_order: int = spec("int", 3, min=1, max=64, doc="highest scattering order of the reference pattern")
    pattern_size: int = spec("int", 11, min=3, max=41, doc="edge of the sample space in voxels (paper: up to 30)")
    pattern_ratio: float = spec("float", 0.8, min=0.0, max=1.0, min_exclusive=True, doc=(
        "cumulative contribution ratio r of kept paths"))
    pattern_paths: int | None = spec("int", None, min=1, doc="n1: paths drawn at random from the kept n2 (None = all)")
    pattern_seed: int = spec("int", 0, doc="seed of the stochastic path selection")
    ms_downsample: int = spec("int", 2, min=1, max=8, doc="multiple scattering computed on a grid this many times coarser")
    aerial_perspective: bool = spec("bool", True, doc="air between cloud and eye (model = atmosphere)")
    ordinates_n: int = spec("int", 4, min=2, max=16, doc=(
        "multiple_scattering = discrete_ordinates: angular resolution n (n cosines x 2n azimuths, spherical harmonics to degree "
        "n - 1, delta-M at degree n)"))
    ordinates_tol: float = spec("float", 1e-3, min=0.0, max=1.0, min_exclusive=True, doc=(
        "discrete_ordinates: relative residual of the GMRES solve"))
    first_order: str = spec("str", "exact", choices=FIRST_ORDER_METHODS, doc=(
        "single scattering of sunlight: exact at any voxel optical depth (line integrals where voxels are thick) or the plain "
        "midpoint march (faster, 11-85 % low at sigma h 0.5-4 per voxel)"))
    sun_near_voxels: float = spec("float", 8.0, min=0.0, max=64.0, min_exclusive=True, doc=(
        "first_order = exact: voxel edges of the sun path integrated exactly before the interpolated rest"))
    dtype: str = spec("str", "float32", choices=("float32", "float64"), doc="tensor precision")
    device: str = spec("str", "auto", choices=("auto", "cpu", "cuda"), doc="auto = cuda when present")


@dataclass
class OutputSection:
    exposure: float | None = spec("float", None, min=-60.0, max=60.0, unit="stops", doc=(
        "PNG preview exposure; default: automatic"))
    aovs: bool = spec("bool", True, doc="write alpha, depth and per-component layers into the EXR")


SECTIONS = {
    "density": DensitySection,
    "medium": MediumSection,
    "sun": SunSection,
    "sky": SkySection,
    "camera": CameraSection,
    "render": RenderSection,
    "output": OutputSection,
}
REQUIRED_SECTIONS = ("density", "medium", "sun", "camera")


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
        out: dict[str, Any] = {}
        for name in SECTIONS:
            sec = dataclasses.asdict(getattr(self, name))
            out[name] = {k: v for k, v in sec.items() if v is not None}
        if len(self._views) > 1:
            out["camera"] = [{k: v for k, v in dataclasses.asdict(c).items() if v is not None} for c in self._views]
        return out


def parse_scene(data: dict, file: str | None = None, base_dir: Path | None = None) -> SceneConfig:
    """Validate a scene dictionary (as loaded from TOML)."""
    if not isinstance(data, dict):
        raise CloudfitInputError("a scene must be a table of sections", file=file)
    for key in data:
        if key not in SECTIONS:
            raise CloudfitInputError("unknown section", file=file, key=key, fix="known sections: " + ", ".join(SECTIONS))
    for key in REQUIRED_SECTIONS:
        if key not in data:
            raise CloudfitInputError("missing section", file=file, key=key, fix=f"add a [{key}] table")
    cam_data = data.get("camera")
    if isinstance(cam_data, list):  # [[camera]]: several views of one scene
        if not cam_data:
            raise CloudfitInputError("an empty camera array", file=file, key="camera",
                                     expected="a [camera] table or one [[camera]] table per view", got=[])
        cameras = [parse_section(CameraSection, c, f"camera[{i}]", file) for i, c in enumerate(cam_data)]
        data = {**data, "camera": cam_data[0]}
    else:
        cameras = None
    parts = {name: parse_section(cls, data.get(name), name, file) for name, cls in SECTIONS.items()}
    if cameras is not None:
        parts["camera"] = cameras[0]
    d: DensitySection = parts["density"]
    given = [k for k in ("metaballs", "metaballs_file", "grid_file") if getattr(d, k) is not None]
    if len(given) != 1:
        raise CloudfitInputError("give exactly one density source", file=file, key="density",
                                 expected="one of metaballs, metaballs_file, grid_file", got=given or None)
    if d.metaballs is not None:
        for i, ball in enumerate(d.metaballs):
            _check_ball(ball, i, file)
    s: SunSection = parts["sun"]
    if s.direction is None and (s.elevation_deg is None or s.azimuth_deg is None):
        raise CloudfitInputError("missing sun position", file=file, key="sun",
                                 expected="elevation_deg and azimuth_deg, or direction", got=None)
    if s.direction is not None and (s.elevation_deg is not None or s.azimuth_deg is not None):
        raise CloudfitInputError("give the sun either as direction or as elevation_deg + azimuth_deg, not both",
                                 file=file, key="sun.direction", expected="one of the two", got="both")
    if s.direction is not None and math.sqrt(sum(x * x for x in s.direction)) < 1e-9:
        raise CloudfitInputError("zero vector", file=file, key="sun.direction", expected="a non-zero vector", got=s.direction)
    for i, c in enumerate(cameras or [parts["camera"]]):
        where = "camera" if cameras is None else f"camera[{i}]"
        if math.dist(c.position, c.look_at) < 1e-9:
            raise CloudfitInputError("camera position equals look_at", file=file, key=f"{where}.look_at",
                                     expected="a point different from camera.position", got=c.look_at)
        fwd = np.subtract(c.look_at, c.position)
        if np.linalg.norm(np.cross(fwd, c.up)) < 1e-9 * np.linalg.norm(fwd) * max(np.linalg.norm(c.up), 1e-30):
            raise CloudfitInputError("camera up is parallel to the view direction", file=file, key=f"{where}.up",
                                     expected="a vector not parallel to look_at - position", got=c.up)
    return SceneConfig(**parts, base_dir=base_dir or Path("."), source=file, cameras=cameras)


def _check_ball(ball: Any, i: int, file: str | None) -> None:
    where = f"density.metaballs[{i}]"
    if not isinstance(ball, dict):
        raise CloudfitInputError("must be a table", file=file, key=where, expected="{centre, radius, density}", got=ball)
    for k in ball:
        if k not in ("centre", "radius", "density"):
            raise CloudfitInputError("unknown key", file=file, key=f"{where}.{k}", fix="known keys: centre, radius, density")
    for k in ("centre", "radius", "density"):
        if k not in ball:
            raise CloudfitInputError("missing key", file=file, key=f"{where}.{k}", fix=f"add {k} to the ball")
    from cloudfit.config import _check_value

    _check_value(ball["centre"], dict(kind="vec3", min=-1e6, max=1e6, min_exclusive=False, max_exclusive=False, choices=None,
                                      unit="km"), f"{where}.centre", file)
    _check_value(ball["radius"], dict(kind="float", min=0.0, max=1e6, min_exclusive=True, max_exclusive=False, choices=None,
                                      unit="km"), f"{where}.radius", file)
    _check_value(ball["density"], dict(kind="float", min=0.0, max=1e6, min_exclusive=False, max_exclusive=False, choices=None,
                                       unit=""), f"{where}.density", file)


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
        c = np.array([b["centre"] for b in d.metaballs], dtype=np.float64).reshape(-1, 3)
        r = np.array([b["radius"] for b in d.metaballs], dtype=np.float64)
        s = np.array([b["density"] for b in d.metaballs], dtype=np.float64)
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
    r = cfg.render
    settings = RenderSettings(step_voxels=r.step_voxels, multiple_scattering=r.multiple_scattering,
                              sky_elements=r.sky_elements, sky_view_grid=r.sky_view_grid,
                              pattern_size=r.pattern_size, pattern_ratio=r.pattern_ratio,
                              pattern_paths=r.pattern_paths, pattern_seed=r.pattern_seed,
                              ms_downsample=r.ms_downsample, max_order=r.max_order,
                              aerial_perspective=r.aerial_perspective, first_order=r.first_order,
                              sun_near_voxels=r.sun_near_voxels, ordinates_n=r.ordinates_n,
                              ordinates_tol=r.ordinates_tol)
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


def scene_format_markdown() -> str:
    """The key-by-key table of docs/scene-format.md."""
    lines = []
    for name, cls in SECTIONS.items():
        req = " (required)" if name in REQUIRED_SECTIONS else ""
        lines.append(f"\n### [{name}]{req}\n")
        lines.append("| key | type | default | unit | meaning |")
        lines.append("|---|---|---|---|---|")
        for key, kind, default, unit, doc in section_doc(cls):
            lines.append(f"| `{key}` | {kind} | `{default}` | {unit} | {doc} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(scene_format_markdown())
