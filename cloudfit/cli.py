"""The ``cloudfit`` command line: render, sky, model, fit, generate.

Bad input (a scene, a config, an image) ends with one line on stderr naming the file, the key, what
was expected and what was found, and exit status 2; never a traceback from deep inside torch."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from cloudfit.errors import CloudfitInputError
from cloudfit.logs import cli_logging

_log = logging.getLogger("cloudfit.cli")


def _stage(name: str, timings: dict, bar=None):
    """Time a stage, log its duration and advance the stage progress bar."""

    class _S:
        def __enter__(self):
            self.t = time.perf_counter()
            if bar is not None:
                bar.set_description(name)

        def __exit__(self, *exc):
            dt = time.perf_counter() - self.t
            timings[name] = dt
            if exc[0] is None:
                if bar is not None:
                    bar.update(1)
                _log.info(f"{name}: {dt:.2f} s")

    return _S()


def cmd_render(args) -> int:
    import numpy as np
    import torch

    from cloudfit.imageio import auto_exposure, check_writable, write_exr, write_png_preview
    from cloudfit.logs import progress_bar
    from cloudfit.presets import preset
    from cloudfit.scene import build_scene, load_scene, parse_scene
    from forward.render import render

    timings: dict[str, float] = {}
    if args.threads is not None:
        if args.threads < 1:
            raise CloudfitInputError("--threads must be >= 1", expected="a positive integer", got=args.threads)
        torch.set_num_threads(args.threads)
    out = check_writable(args.output, "EXR output")
    if out.suffix.lower() != ".exr":
        raise CloudfitInputError("output must be an .exr file", file=str(out), expected="*.exr", got=out.suffix)
    bar = progress_bar(4, "render", "stage", leave=False)
    with _stage("load scene", timings, bar):
        if args.preset:
            cfg = parse_scene(preset(args.preset), file=f"preset:{args.preset}")
        elif args.scene:
            cfg = load_scene(args.scene)
        else:
            raise CloudfitInputError("nothing to render", expected="a SCENE.toml or --preset NAME", got=None)
        for override in args.set or []:
            cfg = _apply_override(cfg, override)
        view = getattr(args, "view", 0)
        if cfg.num_views > 1 or view:
            cfg = cfg.view(view)
    with _stage("build density grid and lights", timings, bar):
        st = build_scene(cfg)
        hull = st.ray_hull()
    with _stage("render", timings, bar), torch.no_grad():
        res = render(st.density, st.medium, st.sun, st.sky, st.camera, st.settings, hull)
    for k, v in res.timings.items():
        _log.info(f"  {k}: {v:.3f} s")
    if res.info:
        _log.info(f"  info: {json.dumps(res.info, default=str)}")
    rgb = res.radiance.float().cpu().numpy()
    if not np.isfinite(rgb).all():  # nothing is written: a bug, reported in one line
        bar.close()
        print(f"cloudfit: error: the render produced {int((~np.isfinite(rgb)).sum())} non-finite pixel values; "
              f"nothing was written; please report this scene", file=sys.stderr)
        return 1
    with _stage("write EXR and PNG", timings, bar):
        layers = {}
        if cfg.output.aovs:
            layers["depth"] = res.depth.float().cpu().numpy()
            for name, comp in res.components.items():
                layers[name] = comp.float().cpu().numpy()
        write_exr(out, rgb, res.alpha.float().cpu().numpy(), layers)
        exposure = cfg.output.exposure if cfg.output.exposure is not None else auto_exposure(rgb)
        png = out.with_suffix(".png")
        write_png_preview(png, rgb, exposure)
    bar.close()
    print(f"wrote {out} and {png} (PNG exposure {exposure:+.2f} stops); total {sum(timings.values()):.2f} s")
    return 0


def _apply_override(cfg, text: str):
    """``--set section.key=value`` (value parsed as TOML; ``cloudfit.config.apply_set``)."""
    from cloudfit.config import apply_set, parse_set
    from cloudfit.scene import parse_scene

    parts, _ = parse_set(text)
    section, key = parts[0], ".".join(parts[1:])
    data = apply_set(cfg.to_dict(), text, file=cfg.source)
    if section == "sun":  # the sun is given one way: the override replaces the other
        if key == "direction":
            data["sun"].pop("elevation_deg", None)
            data["sun"].pop("azimuth_deg", None)
        elif key in ("elevation_deg", "azimuth_deg"):
            data["sun"].pop("direction", None)
    return parse_scene(data, file=cfg.source, base_dir=cfg.base_dir)


def cmd_sky(args) -> int:
    import math
    from pathlib import Path

    from cloudfit.imageio import check_writable
    from cloudfit.sky_export import export_sky

    if Path(args.output).suffix.lower() != ".exr":
        raise CloudfitInputError("output must be an .exr file (the PNG preview is written next to it)",
                                 file=str(args.output), expected="*.exr", got=Path(args.output).suffix or "(none)")
    for name, value in (("--sun-elevation", args.sun_elevation), ("--sun-azimuth", args.sun_azimuth),
                        ("--altitude", args.altitude), ("--ground-albedo", args.ground_albedo)):
        if not math.isfinite(value):
            raise CloudfitInputError("must be a finite number", key=name, expected="a finite number", got=value)
    if not 0.0 <= args.altitude <= 100.0:
        raise CloudfitInputError("out of range", key="--altitude", expected="0..100 km", got=args.altitude)
    check_writable(args.output, "sky EXR")
    t = time.perf_counter()
    for name, value, lo, hi in (("--width", args.width, 8, 16384), ("--height", args.height, 4, 8192)):
        if not lo <= value <= hi:
            raise CloudfitInputError("out of range", key=name, expected=f"{lo}..{hi}", got=value)
    if not -90 <= args.sun_elevation <= 90:
        raise CloudfitInputError("out of range", key="--sun-elevation", expected="-90..90 degrees", got=args.sun_elevation)
    if not 0 <= args.ground_albedo <= 1:
        raise CloudfitInputError("out of range", key="--ground-albedo", expected="0..1", got=args.ground_albedo)
    path = export_sky(args.output, args.sun_elevation, args.sun_azimuth, width=args.width, height=args.height,
                      altitude_km=args.altitude, ground_albedo=args.ground_albedo)
    print(f"wrote {path} in {time.perf_counter() - t:.2f} s")
    return 0


def cmd_model(args) -> int:
    from cloudfit.imageio import check_writable
    from cloudfit.model_cli import model_command

    check_writable(args.output, "scene TOML")
    t = time.perf_counter()
    path = model_command(args.type, args.seed, args.output, n_balls=args.balls, levels=args.levels,
                         flat_bottom=args.flat_bottom)
    print(f"wrote {path} in {time.perf_counter() - t:.2f} s")
    return 0


def cmd_fit(args) -> int:
    from cloudfit.fit.cli import fit_command

    return fit_command(args)


def cmd_generate(args) -> int:
    from cloudfit.dataset import generate_command

    return generate_command(args)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("cloudfit")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


_COMMON_CODES = "2 bad input or a refused request (one line on stderr, nothing written), 130 interrupted"
EXIT_CODES = {
    "render": f"exit codes: 0 written, 1 the render was not finite (nothing written), {_COMMON_CODES}",
    "sky": f"exit codes: 0 written, {_COMMON_CODES}",
    "model": f"exit codes: 0 written, {_COMMON_CODES}",
    "fit": f"exit codes: 0 fit succeeded, 3 it ended poor_fit, no_cloud or failed (the report says why; with "
           f"--batch: any target did), {_COMMON_CODES}",
    "generate": f"exit codes: 0 done (--verify: the dataset is intact), 1 a worker or --verify failed (rerun to "
                f"resume), {_COMMON_CODES}",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cloudfit", description=(
        "Differentiable cloud rendering and fitting after Nishita, Dobashi & Nakamae (SIGGRAPH 1996). "
        "World units are km, extinction km^-1, +z up; see docs/scene-format.md."))
    p.add_argument("--version", action="version", version=f"cloudfit {_version()}")
    p.epilog = ("exit codes: 0 done, 2 bad input or refused request (one line on stderr), 3 fit ended poor_fit or failed, "
                "130 interrupted")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("render", epilog=EXIT_CODES["render"], help="render a scene to linear EXR (+ sRGB PNG preview)",
                       description="Render SCENE.toml (or a built-in preset) to a linear HDR OpenEXR with "
                                   "RGB, alpha = 1 - transmittance and AOV layers (depth in km, per light path "
                                   "radiance), plus an sRGB PNG preview next to it.")
    r.add_argument("scene", nargs="?", help="scene TOML file (see docs/scene-format.md)")
    r.add_argument("--preset", choices=["cumulus", "fractal_cumulus"], help="render a built-in scene instead of a file")
    r.add_argument("-o", "--output", default="render.exr", help="output .exr path (default: render.exr)")
    r.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a scene key, value in TOML syntax (repeatable), "
                        "e.g. --set render.multiple_scattering='\"auto\"'")
    r.add_argument("--view", type=int, default=0, metavar="N",
                   help="with one [[camera]] table per view: render view N (0-based; default 0)")
    r.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; the dataset workers use 1)")
    r.set_defaults(func=cmd_render)

    s = sub.add_parser("sky", epilog=EXIT_CODES["sky"], help="export the atmosphere's sky as an equirectangular EXR",
                       description="Compute the Rayleigh+Mie sky for a sun position and write it as an "
                                   "equirectangular linear EXR (+ PNG preview).")
    s.add_argument("--sun-elevation", type=float, required=True, help="sun elevation in degrees (may be negative)")
    s.add_argument("--sun-azimuth", type=float, default=0.0, help="sun azimuth in degrees, counter-clockwise from +x")
    s.add_argument("--width", type=int, default=1024, help="panorama width in pixels")
    s.add_argument("--height", type=int, default=512, help="panorama height in pixels")
    s.add_argument("--altitude", type=float, default=0.0, help="observer altitude in km")
    s.add_argument("--ground-albedo", type=float, default=0.1, help="Lambertian ground albedo")
    s.add_argument("-o", "--output", default="sky.exr", help="output .exr path")
    s.set_defaults(func=cmd_sky)

    m = sub.add_parser("model", epilog=EXIT_CODES["model"], help="grow a fractal metaball cloud and write a scene",
                       description="Grow a cloud by the paper's fractal metaball method (section 4) and write "
                                   "a scene TOML plus its metaball file.")
    m.add_argument("--type", default="cumulus", help="cumulus, towering_cumulus or cumulonimbus")
    m.add_argument("--seed", type=int, default=0, help="random seed (integer)")
    m.add_argument("--balls", type=int, default=None, help="target number of balls")
    m.add_argument("--levels", type=int, default=None, help="fractal growth levels")
    m.add_argument("--flat-bottom", type=float, default=None, help="0..1, how strongly spawning is suppressed on downward faces")
    m.add_argument("-o", "--output", default="cloud.toml", help="output scene TOML")
    m.set_defaults(func=cmd_model)

    f = sub.add_parser("fit", epilog=EXIT_CODES["fit"], help="fit metaballs, g, albedo (and more) to a target image",
                       description="Fit cloud parameters to a target render (EXR/PNG with known camera) or photo. "
                                   "With no TARGET, fits the built-in synthetic target.")
    from cloudfit.fit.cli import add_fit_arguments  # torch-free: the parser never loads torch

    add_fit_arguments(f)
    f.set_defaults(func=cmd_fit)

    g = sub.add_parser("generate", epilog=EXIT_CODES["generate"], help="generate a synthetic training dataset",
                       description="Draw scenes from a config, render them, write images, labels and AOVs, resumable.")
    from cloudfit.dataset import add_generate_arguments  # torch-free too

    add_generate_arguments(g)
    g.set_defaults(func=cmd_generate)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        with cli_logging():
            return int(args.func(args) or 0)
    except (CloudfitInputError, OSError) as exc:
        print(f"cloudfit: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # a request refused by the memory budget (forward.budget), already one line
        budget = sys.modules.get("forward.budget")
        if budget is None or not isinstance(exc, budget.MemoryBudgetError):
            raise
        print(f"cloudfit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cloudfit: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
