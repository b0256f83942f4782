"""Export a cloudfit scene to Mitsuba 3 (``mi.load_dict``) and render it with volpath: the outside
oracle for the forward model (``pip install mitsuba``; optional).

Mapping (every item checked against the renderer by ``tests/test_mitsuba_oracle.py``):

* camera: ``perspective`` with ``fov`` = the vertical field of view and ``fov_axis = "y"``,
  ``to_world = look_at(position, look_at, up)``, an ``hdrfilm`` of the camera's size with a box
  filter (cloudfit samples pixel centres; the box filter averages over the pixel, which differs only
  at sharp edges);
* sun: ``directional`` with ``direction = -sun.direction`` (Mitsuba gives the direction light
  travels) and ``irradiance`` = the sun's irradiance on a plane normal to the beam;
* constant sky: ``constant`` with the sky radiance (a separate ground radiance cannot be expressed
  by a ``constant`` emitter and is refused);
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
falls to zero over the outermost half voxel (clouds with an empty margin are unaffected), and the
atmosphere's sky (sky.model = "atmosphere") is not exported.
"""

from __future__ import annotations

import glob
import os

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError

TABPHASE_NODES = 4097
DEFAULT_RR_DEPTH = 1_000_000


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


def scene_dict(grid, medium, sun, sky, camera, spp: int = 64, max_depth: int = -1,
               rr_depth: int = DEFAULT_RR_DEPTH, mi=None) -> dict:
    """A Mitsuba 3 scene dict (see the module docstring) for ``mi.load_dict``.

    Args:
        grid: ``forward.grid.DensityGrid`` (density, dimensionless) on its box (km).
        medium: ``forward.lights.Medium``; sun: ``Sun``; sky: ``ConstantSky``; camera: ``PinholeCamera``.
        spp: samples per pixel of the sampler.
        max_depth: volpath's longest path (-1 unlimited, 2 = single scattering only).
        rr_depth: depth at which Russian roulette starts (large = off).
        mi: the mitsuba module with a variant set (default: ``mitsuba_module()``).
    """
    from forward.lights import ConstantSky

    mi = mi or mitsuba_module()
    if not isinstance(sky, ConstantSky):
        raise CloudfitInputError("only a constant sky can be exported to Mitsuba", key="sky.model",
                                 expected="constant", got=type(sky).__name__)
    if sky.ground_radiance is not None and not np.allclose(_np(sky.ground_radiance), _np(sky.radiance)):
        raise CloudfitInputError("a separate ground radiance cannot be exported to Mitsuba", key="sky.ground_radiance",
                                 expected="None (same as the sky)", got=_np(sky.ground_radiance).tolist())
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
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": _np(sky.radiance).reshape(3).tolist()}},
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
