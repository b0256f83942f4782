"""What a fit is made of before it runs: the render settings of its model (coarse, final, the
model-error check), the scene model and base state built from a target and the options, the
initial balls and exposure, and the pyramid's grid resolutions (see ``cloudfit.fit``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from cloudfit.fit.options import FitOptions
from cloudfit.fit.targets import Target

__all__ = ["build_model", "initial_state", "level_resolution", "photo_camera", "fit_render_settings",
           "final_render_settings", "model_check_settings", "model_check_name",
           "pinned_auto_settings"]


def _dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[name]



def photo_camera(target: Target, options: FitOptions):
    from forward.camera import PinholeCamera

    p = math.radians(options.photo_pitch_deg)
    D = options.photo_distance_km
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    return PinholeCamera(t([0.0, 0.0, 0.0]), t([0.0, D * math.cos(p), D * math.sin(p)]), t([0.0, 0.0, 1.0]),
                         options.photo_fov_deg, target.width, target.height)


def fit_render_settings(settings, options: FitOptions, sky):
    """The render settings of the fit's model: ``options.model`` applied to the scene's settings
    (full: orders >= 2 by ``ms_method`` and ``sky_elements`` sky elements, none where the sky is
    black; single: first order only; scene: unchanged)."""
    from dataclasses import replace

    from forward.lights import ConstantSky

    if options.model == "scene":
        return settings
    if options.model == "single":
        return replace(settings, multiple_scattering="none", sky_elements=0)
    black = isinstance(sky, ConstantSky) and float(sky.radiance.abs().max()) == 0.0 and (
        sky.ground_radiance is None or float(sky.ground_radiance.abs().max()) == 0.0)
    return replace(settings, multiple_scattering=options.ms_method, sky_elements=0 if black else options.sky_elements,
                   ordinates_n=options.ordinates_n)


#: ``final_ordinates_n`` left unset and three or more views: the last stage's discrete ordinates n.
#: On the ten three-view Mitsuba targets with g free (docs/fitting.md, "g free from three views")
#: the n = 2 model ranked the fitted thin, low-g cloud above the truth on four of eight, where n = 6
#: ranked the truth first on all eight; with this final stage and g started at the prior's mean the
#: median g error went from -0.09 to +0.015 (|error| 0.014-0.081). Measured with three views only;
#: one or two keep the cheaper n.
MULTIVIEW_FINAL_ORDINATES_N = 4


def final_render_settings(settings, options: FitOptions, num_views: int = 1):
    """The last stage's settings: ``final_ms_method`` in place of ``ms_method`` (model = full);
    "auto" is resolved later, once, by ``pinned_auto_settings``; ``final_ordinates_n`` in place of
    ``ordinates_n`` where given (coarse to fine in angular resolution), else, with ``num_views`` >= 3,
    at least ``MULTIVIEW_FINAL_ORDINATES_N``."""
    if options.model != "full":
        return settings
    if options.final_ordinates_n is not None:
        settings = dataclasses.replace(settings, ordinates_n=options.final_ordinates_n)
    elif num_views >= 3:
        settings = dataclasses.replace(settings, ordinates_n=max(settings.ordinates_n, MULTIVIEW_FINAL_ORDINATES_N))
    if options.final_ms_method == "same":
        return settings
    return dataclasses.replace(settings, multiple_scattering=options.final_ms_method, tolerance=options.tolerance)


def model_check_settings(settings, options: FitOptions, sky):
    """The render settings of the uncertainties' model-error check: the final settings with the
    orders >= 2 and the sky light by discrete ordinates at ``uncertainty_model_check_n`` (or the
    fit's own n where that is higher) on a multiple-scattering grid ``uncertainty_model_check_grid``
    times finer (``ms_downsample // grid``, at least 1); None when the check is off, the fit's model
    is already that (or finer), or ``model = "scene"`` (the scene's render settings are then the model
    by the user's word: a target rendered with them)."""
    n = options.uncertainty_model_check_n
    downsample = max(1, int(settings.ms_downsample) // int(options.uncertainty_model_check_grid))
    if n == 0 or options.model == "scene" or (settings.multiple_scattering == "discrete_ordinates"
                                              and settings.ordinates_n >= n and settings.ms_downsample <= downsample):
        return None
    if settings.multiple_scattering == "discrete_ordinates":  # never coarser in angle than the fit itself
        n = max(n, int(settings.ordinates_n))
    full = fit_render_settings(settings, options.replace(model="full", ms_method="discrete_ordinates", ordinates_n=n),
                               sky)
    return dataclasses.replace(full, ordinates_tol=min(settings.ordinates_tol, 1e-4), ms_downsample=downsample)


def model_check_name(check) -> str:
    """How the report names the check model: ``discrete_ordinates n = 6, ms_downsample 1``."""
    return f"discrete_ordinates n = {check.ordinates_n}, ms_downsample {check.ms_downsample}"


def pinned_auto_settings(settings, model, state, width: int, height: int, resolution: int, info: dict):
    """``final_ms_method = "auto"``: the method ``forward.auto`` chooses for this state (the first
    view, full size), chosen once and kept in ``info["final_ms_choice"]`` so that every later render,
    the uncertainties and a resumed fit use the same one. Other settings are returned unchanged."""
    if settings.multiple_scattering != "auto":
        return settings
    choice = info.get("final_ms_choice")
    if choice is None:
        model.settings = settings
        with torch.no_grad():
            _, _, out = model.render(state, width, height, 0, resolution)
        if out is None:  # no balls: nothing to scatter
            choice = dict(method="none", ordinates_n=settings.ordinates_n, chosen="none", why="no cloud")
        else:
            report = out.info["auto"]
            choice = {k: report[k] for k in ("method", "ordinates_n", "chosen", "met", "why", "estimated_error", "seconds")}
        info["final_ms_choice"] = choice
    return dataclasses.replace(settings, multiple_scattering=choice["method"], ordinates_n=int(choice["ordinates_n"]))


def photo_sun(target: Target, options: FitOptions) -> dict | None:
    """The sun of a photo from when and where it was taken (``cloudfit.solar``), or None when that is
    not known: the ``photo_time`` / ``photo_latitude_deg`` / ``photo_longitude_deg`` options, else
    (``photo_metadata``) the photo's EXIF; the heading (``photo_heading_deg`` or the EXIF's true-north
    GPSImgDirection) places the sun's azimuth relative to the camera too. A sun below the horizon is
    refused (a photo lit by the sun has it above; a wrong UTC offset or longitude sign is the usual
    cause)."""
    from cloudfit.errors import CloudfitInputError
    from cloudfit.solar import camera_relative_azimuth, parse_time, solar_position

    meta = {}
    if options.photo_metadata:
        from cloudfit.imageio import read_photo_metadata

        meta = read_photo_metadata(target.path)
    if options.photo_time:
        when, lat, lon, source = options.photo_time, options.photo_latitude_deg, options.photo_longitude_deg, "options"
    elif {"time", "latitude_deg", "longitude_deg"} <= meta.keys():
        when, lat, lon, source = meta["time"], meta["latitude_deg"], meta["longitude_deg"], "EXIF"
    else:
        if options.photo_heading_deg is not None:
            raise CloudfitInputError("a heading needs the photo's time and place", key="fit.photo_heading_deg",
                                     file=target.path, expected="photo_time, photo_latitude_deg and photo_longitude_deg "
                                     "(or EXIF time and GPS)", got=options.photo_heading_deg)
        return None
    assert lat is not None and lon is not None  # set together (FitOptions checks the options' three)
    heading = options.photo_heading_deg if options.photo_heading_deg is not None else meta.get("heading_deg")
    pos = solar_position(parse_time(when), float(lat), float(lon))
    if pos.elevation_deg <= 0.0:
        raise CloudfitInputError("the sun was below the horizon at the photo's time and place", key="fit.photo_time",
                                 file=target.path, expected="a time and place with the sun above the horizon",
                                 got=f"elevation {pos.elevation_deg:.1f} deg at {when}, {lat} N, {lon} E ({source})",
                                 fix="check the UTC offset of the time and the longitude's sign (east positive)")
    out = dict(source=source, time=when, latitude_deg=float(lat), longitude_deg=float(lon),
               elevation_deg=pos.elevation_deg, compass_azimuth_deg=pos.azimuth_deg)
    if heading is not None:
        out.update(heading_deg=float(heading), azimuth_deg=camera_relative_azimuth(pos.azimuth_deg, float(heading)))
    return out


def build_model(target: Target, options: FitOptions):
    """(SceneModel, base CloudState, free groups) for a target."""
    from cloudfit.fit.init import initial_sun_from_image
    from cloudfit.fit.losses import image_pyramid
    from cloudfit.fit.params import CloudState, SceneModel
    from forward.lights import ConstantSky, angles_from_direction
    from forward.render import RenderSettings

    dtype = _dtype(options.dtype)
    free = options.free_groups(target.kind)
    if "albedo" in free and not options.albedo_init > options.albedo_min:
        from cloudfit.errors import CloudfitInputError

        raise CloudfitInputError("the initial albedo must lie above albedo_min when the albedo is fitted",
                                 key="fit.albedo_init", expected=f"> {options.albedo_min}", got=options.albedo_init,
                                 fix="raise albedo_init or lower albedo_min")
    t = lambda v: torch.as_tensor(float(v), dtype=torch.float64)  # noqa: E731
    if target.scene_cfg is not None:
        from cloudfit.scene import build_scene

        cfg = target.scene_cfg
        st = build_scene(cfg, device="cpu", dtype=torch.float64)
        camera = st.camera
        if (camera.width, camera.height) != (target.width, target.height):
            from cloudfit.fit.params import scaled_camera

            camera = scaled_camera(camera, target.width, target.height)
        settings = fit_render_settings(st.settings, options, st.sky)
        sky = st.sky
        sun_irr = st.sun.irradiance
        sun_dir = st.sun.direction.double()
        phase, rf = cfg.medium.phase, cfg.medium.rayleigh_fraction
        extinction = cfg.medium.extinction_scale
        resolution = options.grid_resolution or cfg.density.resolution
        margin = cfg.density.margin_voxels
        el, az = angles_from_direction(sun_dir)
    else:
        camera = photo_camera(target, options)
        sky_med = np.median(target.background.reshape(-1, 3), 0) if target.background is not None else [0.05, 0.08, 0.15]
        sky = ConstantSky(torch.tensor(np.asarray(sky_med, dtype=np.float64)))
        settings = fit_render_settings(RenderSettings(), options if options.model != "scene" else
                                       options.replace(model="full"), sky)
        sun_irr = torch.ones(3, dtype=torch.float64)
        sun_dir = None
        phase, rf = "cornette_shanks", 0.05
        extinction = options.photo_extinction
        resolution = options.grid_resolution or 64
        margin = 1.0
        el, az = initial_sun_from_image(target.image, target.cloud, camera)
        known = photo_sun(target, options)
        if known is not None:  # the sun's elevation (and with a heading its azimuth) held at where it was
            target.info["sun_from_time_and_place"] = known
            el = known["elevation_deg"]
            az = known.get("azimuth_deg", az)
            instead = () if "azimuth_deg" in known else ("sun_azimuth",)  # the whole sun held, or its elevation
            free = tuple(x for g in free for x in (instead if g == "sun" else (g,)))
    background = "image" if (target.kind == "photo" and target.background is not None) else "scene"
    bgs = []
    if background == "image":
        bgs = image_pyramid(torch.as_tensor(target.background, dtype=dtype), options.levels)
    model = SceneModel(camera=camera, settings=settings, sky=sky, sun_irradiance=sun_irr, sun_direction=sun_dir,
                       phase_model=phase, rayleigh_fraction=float(rf), resolution=int(resolution),
                       margin_voxels=float(margin), background=background, background_images=bgs,
                       sun_free="sun" in free or "sun_azimuth" in free, dtype=dtype)
    z = torch.zeros(0, dtype=torch.float64)
    base = CloudState(torch.zeros(0, 3, dtype=torch.float64), z, z, t(options.initial_g()), t(options.albedo_init),
                      t(extinction), t(el), t(az), t(0.0), torch.zeros(2, dtype=torch.float64), t(1.0))
    return model, base, free


def initial_state(target: Target, model, base, options: FitOptions, views: list | None = None):
    """Initial balls (from the cloud mask) and, when exposure is free, the exposure that best matches
    the cloud pixels' brightness. ``views``: (target, model) of every view, view 0 first, when there
    are several (``options.init_views`` then picks the visual hull's start). Returns (state, discs, info)."""
    from cloudfit.fit.init import camera_depth, initial_balls

    depth = options.depth_km or (camera_depth(model.camera) if target.kind == "render" or target.scene_cfg is not None
                                 else options.photo_distance_km)
    c, r, d, discs = initial_balls(target.cloud, model.camera, depth, float(base.extinction_scale), target.alpha,
                                   options.max_balls_for(target.kind), options.init_coverage, options.min_radius_px)
    info: dict = dict(depth_km=depth, initial_balls=len(discs))
    if views is not None and len(views) > 1 and options.init_views != "first" and len(discs) > 0:
        from cloudfit.fit.hull_init import hull_balls

        ch, rh, dh, hinfo = hull_balls([m.camera for _, m in views], [t.cloud for t, _ in views], (c, r, d),
                                       max_balls=options.max_balls_for(target.kind), coverage=options.init_coverage)
        info["hull"] = hinfo
        if ch.shape[0] > 0:
            c, r, d = ch, rh, dh
            info["initial_balls"] = int(ch.shape[0])
    state = base.with_balls(c, r, d)
    return state, discs, info


def level_resolution(full_res: int, level: int) -> int:
    """Voxels along the longest axis at pyramid level ``level``: the full grid at levels 0 and 1
    (so the half-size stage already sees the final discretisation of the balls), halved per level
    beyond, at least 24."""
    return max(min(24, full_res), int(round(full_res / 2 ** max(level - 1, 0))))


def _exposure_init(state, model, target, levels_data, free):
    """Least-squares gain of the cloud light on the cloud pixels (coarsest level), as stops."""
    if "exposure" not in free or state.num_balls == 0 or target.exposure_known:
        return state
    from dataclasses import replace

    data = levels_data[-1]
    with torch.no_grad():
        img, alpha, out = model.render(state, data.width, data.height, data.level,
                                       level_resolution(model.resolution, data.level))
        if out is None:
            return state
        m = (data.cloud & (data.weight > 0))[..., None].to(img.dtype)
        if model.background == "image":
            from cloudfit.fit.params import sky_light_part

            sky = sky_light_part(out)  # in the image's units already: not scaled by the gain
            cloud = (out.radiance - out.components["background"]) - sky
            bg = model._background(data.level, data.height, data.width, None)
            rhs = data.image.to(img.dtype) - out.transmittance[..., None] * bg - sky
        else:
            cloud = out.radiance
            rhs = data.image.to(img.dtype)
        num = (m * cloud * rhs).sum()
        den = (m * cloud * cloud).sum()
        if float(den) <= 0 or float(num) <= 0:
            return state
        gain = float(num / den)
    return replace(state, exposure_stops=torch.tensor(math.log2(gain), dtype=torch.float64))
