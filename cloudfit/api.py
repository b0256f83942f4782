"""The public rendering API: a validated, immutable ``Scene`` and ``render(scene, **overrides)``.

    import cloudfit
    scene = cloudfit.Scene.from_preset("cumulus").with_camera(width=160, height=120)
    result = cloudfit.render(scene)                       # forward.render.RenderResult
    image = result.numpy()                                # (H, W, 3) float64 linear radiance
    g = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    cloudfit.render(scene, g=g, dtype=torch.float64).radiance.mean().backward()   # d mean / d g

``render`` applies the metaballs' ray hull itself (a render without it marches empty space and is
slightly different). Fields that accept tensors for gradients (their types say so:
``float | Scalar``, ``Volume``, see ``forward.types``): ``g``, ``albedo``, ``extinction_scale``
(scalars: a number or any shape-() tensor) and ``density`` (a (nx, ny, nz) tensor replacing the
scene's voxel grid on the same box; the ray hull is then not applied, since the balls no longer
describe the cloud). Every other keyword is a ``[render]`` setting (``multiple_scattering``,
``sky_elements``, ``first_order``, ...), validated as in a scene file.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from cloudfit.errors import CloudfitInputError
from forward.render import RenderResult
from forward.types import Scalar, Volume

if TYPE_CHECKING:
    from cloudfit.scene import SceneTensors

__all__ = ["Scene", "render"]


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene (``cloudfit.scene.SceneConfig``); ``with_*`` return modified copies."""

    config: Any

    @staticmethod
    def from_preset(name: str) -> Scene:
        """A built-in scene: ``cloudfit.presets.PRESETS`` (e.g. "cumulus")."""
        from cloudfit.presets import preset
        from cloudfit.scene import parse_scene

        return Scene(parse_scene(preset(name), file=f"preset:{name}"))

    @staticmethod
    def load(path: str | Path) -> Scene:
        """A scene TOML file (docs/scene-format.md)."""
        from cloudfit.scene import load_scene

        return Scene(load_scene(path))

    @staticmethod
    def from_dict(data: dict, base_dir: str | Path | None = None) -> Scene:
        from cloudfit.scene import parse_scene

        return Scene(parse_scene(data, file="<dict>", base_dir=Path(base_dir) if base_dir else None))

    def to_dict(self) -> dict:
        return self.config.to_dict()

    def _with(self, section: str, **values) -> Scene:
        from cloudfit.scene import parse_scene

        d = self.to_dict()
        d.setdefault(section, {}).update(values)
        if section == "sun" and ("elevation_deg" in values or "azimuth_deg" in values):
            d["sun"].pop("direction", None)
        if section == "sun" and "direction" in values:
            d["sun"].pop("elevation_deg", None)
            d["sun"].pop("azimuth_deg", None)
        return Scene(parse_scene(d, file=self.config.source, base_dir=self.config.base_dir))

    def with_camera(self, **values) -> Scene:
        """E.g. ``with_camera(width=320, height=240, fov_deg=40)``."""
        return self._with("camera", **values)

    def with_sun(self, **values) -> Scene:
        return self._with("sun", **values)

    def with_medium(self, **values) -> Scene:
        return self._with("medium", **values)

    def with_render(self, **values) -> Scene:
        return self._with("render", **values)

    def tensors(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None) -> SceneTensors:
        """``cloudfit.scene.SceneTensors`` (grid, medium, sun, sky, camera, settings): the density
        values (nx, ny, nz), the medium's scalars as 0-d tensors, sun direction and irradiance (3,)
        each."""
        from cloudfit.scene import build_scene

        return build_scene(self.config, device=device, dtype=dtype)


def render(scene: Scene | str | Path, *, device: str | torch.device | None = None, dtype: torch.dtype | None = None,
           g: float | Scalar | None = None, albedo: float | Scalar | None = None,
           extinction_scale: float | Scalar | None = None, density: Volume | None = None,
           **render_settings) -> RenderResult:
    """Render a scene; returns ``forward.render.RenderResult`` (``radiance`` (H, W, 3), ``alpha``,
    ``transmittance``, ``depth`` (H, W), ``components`` ((H, W, 3) each), ``timings``, ``info``;
    ``numpy()``), with H, W the camera's height and width.

    Args:
        scene: a ``Scene``, or a path to a scene TOML.
        device, dtype: default the scene's ``[render]`` device / dtype.
        g, albedo, extinction_scale: replace the medium's; numbers or 0-d tensors (tensors keep
            their gradients).
        density: (nx, ny, nz) tensor replacing the voxel grid (same box and shape; differentiable).
        **render_settings: ``[render]`` keys, validated like a scene file's.
    """
    from forward.grid import DensityGrid
    from forward.render import render as forward_render

    if not isinstance(scene, Scene):
        scene = Scene.load(scene)
    if render_settings:
        unknown = [k for k in render_settings if k in ("device", "dtype")]
        if unknown:
            raise CloudfitInputError("pass device and dtype as their own arguments", key=unknown[0])
        scene = scene.with_render(**render_settings)
    st = scene.tensors(device=device, dtype=dtype)
    vdtype, vdev = st.density.values.dtype, st.density.values.device

    def as_t(x):
        if isinstance(x, torch.Tensor):
            return x.to(dtype=vdtype, device=vdev)
        return torch.tensor(float(x), dtype=vdtype, device=vdev)

    medium = st.medium
    if g is not None or albedo is not None or extinction_scale is not None:
        medium = dataclasses.replace(medium, **{k: as_t(v) for k, v in (("g", g), ("albedo", albedo),
                                                                       ("extinction_scale", extinction_scale))
                                                if v is not None})
    grid, hull = st.density, st.ray_hull()
    if density is not None:
        if tuple(density.shape) != tuple(st.density.values.shape):
            raise CloudfitInputError("density tensor of another shape", key="density",
                                     expected=str(tuple(st.density.values.shape)), got=str(tuple(density.shape)))
        grid, hull = DensityGrid(density.to(dtype=vdtype, device=vdev), st.density.spec), None
    return forward_render(grid, medium, st.sun, st.sky, st.camera, st.settings, hull)
