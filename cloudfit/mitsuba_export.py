"""Export a cloudfit scene to Mitsuba 3 (``mi.load_dict``) and render it with volpath: the outside
oracle for the forward model (``pip install mitsuba``; optional).

Mapping (every item checked against the renderer by ``tests/test_mitsuba_oracle.py``):

* camera: ``perspective`` with ``fov`` = the vertical field of view and ``fov_axis = "y"``,
  ``to_world = look_at(position, look_at, up)``, an ``hdrfilm`` of the camera's size with a box
  filter (cloudfit samples pixel centres; the box filter averages over the pixel, which differs only
  at sharp edges);
* sun: ``directional`` with ``direction = -sun.direction`` (Mitsuba gives the direction light
  travels) and ``irradiance`` = the sun's irradiance on a plane normal to the beam;
* sky: a ``ConstantSky`` without a separate ground radiance as ``constant``; any other sky (the
  atmosphere's, or a constant sky with its own ground radiance) as an ``envmap`` of
  ``sky.radiance`` on an equirectangular image (``cloudfit.sky_export``'s convention, Blender's: z
  up, the centre column looking along +x, azimuth decreasing to the right; rows at Mitsuba's lookup
  elevations, the first and last on the poles: ``equirect_directions(..., rows="poles")``) with
  ``to_world`` = ``ENVMAP_TO_WORLD``, the rotation that takes Mitsuba's y-up envmap frame (u = 0
  looking along -z, u = 1/4 along +x) onto it: local x -> world y, local y -> world z, local z ->
  world x. The sun's disc is not in the map (the sun is the ``directional`` emitter);
* cloud: a ``cube`` with a ``null`` BSDF around the grid box, whose interior is a ``heterogeneous``
  medium: ``sigma_t`` = a ``gridvolume`` of the density (trilinear; its ``to_world`` maps the unit
  cube onto the grid box, so voxel centres sit where cloudfit puts them) times ``scale`` =
  ``extinction_scale``; ``albedo``; the phase function as ``hg`` (Henyey-Greenstein), ``isotropic``,
  or a ``tabphase`` table for Cornette-Shanks, Rayleigh and mixtures (``TABPHASE_NODES`` values of
  cloudfit's own phase function on a regular grid of cos(theta), first value at cos = -1, i.e.
  back-scattering, in the scattering-angle convention of ``forward.phase``);
* integrator: ``volpath`` with ``max_depth`` (-1 = unlimited; 2 = single scattering) and
  ``rr_depth`` large by default: Mitsuba's default Russian roulette leaves fireflies at albedo 0.99.

Differences that remain: Mitsuba clamps the grid lookup at the box faces where cloudfit's field
falls to zero over the outermost half voxel (clouds with an empty margin are unaffected); the
envmap is bilinear between its pixels (``ENVMAP_SIZE``: 0.35 degrees, far finer than the sky's
structure, but a constant sky's sharp horizon is spread over one pixel row); and Mitsuba has no air
between the cloud and the camera, so compare with ``RenderSettings.aerial_perspective = False``.
"""

from __future__ import annotations

import glob
import os

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError

TABPHASE_NODES = 4097
DEFAULT_RR_DEPTH = 1_000_000
ENVMAP_SIZE = (1024, 512)  # (width, height) of an exported sky
# Mitsuba's envmap frame (y up, u = 0 towards -z, u = 1/4 towards +x) -> cloudfit's equirectangular one
ENVMAP_TO_WORLD = ((0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def _float(x) -> float:
    a = _np(x)
    if a.size != 1:
        raise CloudfitInputError("expected one number", expected="a scalar", got=a.shape)
    return float(a.reshape(()))


def find_libllvm() -> str | None:
    """Path of a libLLVM that drjit's LLVM backend can use (``DRJIT_LIBLLVM_PATH`` if set, else
    Debian's ``libllvm19``), or None."""
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.exists(env):
        return env
    for pattern in ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19*", "/usr/lib/*/libLLVM-19.so*", "/usr/lib/llvm-19/lib/libLLVM*.so*"):
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[0]
    return None


def mitsuba_module(variant: str | None = None):
    """Import mitsuba and set a variant: ``variant``, or ``llvm_ad_rgb`` where a libLLVM is found
    (much faster, multi-threaded), else ``scalar_rgb``; ``CLOUDFIT_MITSUBA_VARIANT`` overrides the
    automatic choice. Returns the module."""
    variant = variant or os.environ.get("CLOUDFIT_MITSUBA_VARIANT") or None
    if variant is None or variant.startswith("llvm"):
        lib = find_libllvm()
        if lib is not None:
            os.environ.setdefault("DRJIT_LIBLLVM_PATH", lib)
        elif variant is not None:
            raise CloudfitInputError("the llvm variants need libLLVM", key="variant", expected="libllvm19 installed "
                                     "(apt-get install libllvm19) or DRJIT_LIBLLVM_PATH", got=variant)
        variant = variant or ("llvm_ad_rgb" if lib is not None else "scalar_rgb")
    import mitsuba as mi

    try:
        mi.set_variant(variant)
    except Exception:
        if variant != "scalar_rgb":
            mi.set_variant("scalar_rgb")
        else:
            raise
    return mi


def phase_dict(medium) -> dict:
    """The medium's phase function as a Mitsuba phase plugin dict."""
    from forward.phase import phase_function

    model = medium.phase_model
    g = _float(medium.g)
    rf = _float(medium.rayleigh_fraction) if model not in ("rayleigh", "isotropic") else 0.0
    if model == "isotropic" and rf == 0.0:
        return {"type": "isotropic"}
    if model == "henyey_greenstein" and rf == 0.0:
        return {"type": "hg", "g": g}
    mu = torch.linspace(-1.0, 1.0, TABPHASE_NODES, dtype=torch.float64)
    values = phase_function(mu, g, model, rf).numpy()
    return {"type": "tabphase", "values": ", ".join(f"{v:.10g}" for v in values)}


def envmap_image(sky, width: int = ENVMAP_SIZE[0], height: int = ENVMAP_SIZE[1]) -> np.ndarray:
    """``sky.radiance`` as a (height, width, 3) float32 equirectangular image at Mitsuba's envmap
    lookup directions (``cloudfit.sky_export.equirect_directions(..., rows="poles")``; with
    ``ENVMAP_TO_WORLD`` it is Mitsuba's envmap).
    Radiance must be finite and non-negative."""
    from cloudfit.sky_export import equirect_directions
    from forward.sky_light import as_radiance_function

    try:
        radiance = as_radiance_function(sky)
    except TypeError:
        raise CloudfitInputError("the sky cannot be exported to Mitsuba", key="sky",
                                 expected="a ConstantSky or a sky with radiance(directions)",
                                 got=type(sky).__name__) from None
    ref = getattr(sky, "sun_direction", None)
    dtype = ref.dtype if torch.is_tensor(ref) else torch.float64
    device = ref.device if torch.is_tensor(ref) else None
    dirs = equirect_directions(int(width), int(height), dtype=dtype, device=device, rows="poles")
    with torch.no_grad():
        img = _np(radiance(dirs.reshape(-1, 3))).reshape(int(height), int(width), -1)
    if img.shape[-1] != 3 or not np.all(np.isfinite(img)) or img.min() < 0:
        raise CloudfitInputError("the sky's radiance cannot be exported", key="sky",
                                 expected="finite, non-negative RGB", got=f"shape {img.shape}, min {np.nanmin(img):.3g}")
    return img.astype(np.float32)


def sky_dict(sky, mi) -> dict:
    """The sky as a Mitsuba emitter dict: ``constant`` for a ``ConstantSky`` without its own ground
    radiance, else an ``envmap`` of ``envmap_image(sky)``."""
    from forward.lights import ConstantSky

    if isinstance(sky, ConstantSky) and (sky.ground_radiance is None
                                         or np.allclose(_np(sky.ground_radiance), _np(sky.radiance))):
        return {"type": "constant", "radiance": {"type": "rgb", "value": _np(sky.radiance).reshape(3).tolist()}}
    return {"type": "envmap", "bitmap": mi.Bitmap(envmap_image(sky)),
            "to_world": mi.ScalarTransform4f([list(r) for r in ENVMAP_TO_WORLD])}


def scene_dict(grid, medium, sun, sky, camera, spp: int = 64, max_depth: int = -1,
               rr_depth: int = DEFAULT_RR_DEPTH, mi=None) -> dict:
    """A Mitsuba 3 scene dict (see the module docstring) for ``mi.load_dict``.

    Args:
        grid: ``forward.grid.DensityGrid`` (density, dimensionless) on its box (km).
        medium: ``forward.lights.Medium``; sun: ``Sun``; sky: ``ConstantSky`` or any sky with
            ``radiance(directions)`` (``sky_dict``); camera: ``PinholeCamera``.
        spp: samples per pixel of the sampler.
        max_depth: volpath's longest path (-1 unlimited, 2 = single scattering only).
        rr_depth: depth at which Russian roulette starts (large = off).
        mi: the mitsuba module with a variant set (default: ``mitsuba_module()``).
    """
    mi = mi or mitsuba_module()
    sky_emitter = sky_dict(sky, mi)
    T = mi.ScalarTransform4f
    spec = grid.spec
    lo, hi = np.array(spec.lower), np.array(spec.upper)
    values = _np(grid.values).clip(min=0.0).astype(np.float32)  # (nx, ny, nz)
    volume = mi.TensorXf(np.ascontiguousarray(values.transpose(2, 1, 0))[..., None])  # (z, y, x, 1), x fastest
    box_to_world = T().translate(lo.tolist()).scale((hi - lo).tolist())
    albedo = _np(medium.albedo).reshape(-1)
    albedo_v = {"type": "rgb", "value": (albedo if albedo.size == 3 else np.repeat(albedo, 3)).tolist()}
    med = {
        "type": "heterogeneous",
        "albedo": albedo_v,
        "sigma_t": {"type": "gridvolume", "data": volume, "to_world": box_to_world, "filter_type": "trilinear"},
        "scale": _float(medium.extinction_scale),
        "phase": phase_dict(medium),
        "sample_emitters": True,
    }
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    pos, look, up = (_np(v).tolist() for v in (camera.position, camera.look_at, camera.up))
    sun_dir = _np(sun.direction)
    sun_dir = sun_dir / np.linalg.norm(sun_dir)
    return {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": int(rr_depth)},
        "sensor": {
            "type": "perspective", "fov": float(camera.fov_y_deg), "fov_axis": "y",
            "to_world": T().look_at(origin=pos, target=look, up=up),
            "film": {"type": "hdrfilm", "width": int(camera.width), "height": int(camera.height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "sun": {"type": "directional", "direction": (-sun_dir).tolist(),
                "irradiance": {"type": "rgb", "value": _np(sun.irradiance).reshape(3).tolist()}},
        "sky": sky_emitter,
        "cloud": {"type": "cube", "to_world": T().translate(centre.tolist()).scale(half.tolist()),
                  "bsdf": {"type": "null"}, "interior": med},
    }


def render_mitsuba(grid, medium, sun, sky, camera, spp: int = 64, max_depth: int = -1, seed: int = 0,
                   rr_depth: int = DEFAULT_RR_DEPTH, variant: str | None = None, passes: int = 1) -> np.ndarray:
    """Render the scene with Mitsuba 3 volpath; returns linear RGB (H, W, 3) float64, the mean of
    ``passes`` independent renders of ``spp`` samples each (seeds ``seed``, ``seed + 1``, ...), so
    a reference can be built from independent halves (``passes = 2`` and two calls) for its noise."""
    mi = mitsuba_module(variant)
    scene = mi.load_dict(scene_dict(grid, medium, sun, sky, camera, spp, max_depth, rr_depth, mi))
    acc = None
    for k in range(int(passes)):
        img = np.asarray(mi.render(scene, spp=int(spp), seed=int(seed) + k), dtype=np.float64)[..., :3]
        acc = img if acc is None else acc + img
    return acc / int(passes)
