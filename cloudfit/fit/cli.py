"""``cloudfit fit [TARGET] [-o OUTDIR] [--scene SCENE.toml] [--mask MASK.png] [--solver ...] [--resume]``.

With no TARGET a built-in synthetic target is fitted (a random 7-ball cloud with water-cloud optics,
rendered with the full model at 64x64 with a known camera and sun) and the recovered g / albedo
are printed next to the truth."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from cloudfit.errors import CloudfitInputError

_log = logging.getLogger(__name__)


# the solvers' names, here so that the parser (`cloudfit --help`) need not import the options' schema
# (pydantic); tests/test_packaging.py checks that they are cloudfit.fit.options.SOLVERS
CLI_SOLVERS = ("adam", "lbfgs", "lm", "dogleg", "gauss_newton", "bfgs")


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", nargs="*", help="target image: .exr / .png render (with --scene) or a .jpg/.png photo; "
                                             "several: views of one cloud, the i-th seen by the scene's i-th "
                                             "[[camera]]; omitted: fit the built-in synthetic target")
    p.add_argument("-o", "--output", default="fit_out", help="output directory (default: fit_out)")
    p.add_argument("--scene", help="scene TOML with the target's camera, sun, sky and render settings (its balls are ignored)")
    p.add_argument("--mask", help="mask image overriding the automatic one: white = cloud, black = sky, grey = ignore")
    p.add_argument("--kind", choices=["auto", "render", "photo"], default="auto",
                   help="render (known camera and sun; needs --scene) or photo (default: render if --scene is given)")
    p.add_argument("--solver", choices=CLI_SOLVERS, help="one solver for every stage: adam, lbfgs, lm, dogleg, gauss_newton, "
                                                         "bfgs (default: adam on the coarse stages, then lm at full size)")
    p.add_argument("--free", help="comma-separated free groups, e.g. centres,radii,densities,g,albedo")
    p.add_argument("--loss", help="loss terms, e.g. 'l2' or 'l2=1,ssim=0.1'")
    p.add_argument("--iters", help="iterations per stage, coarse to fine, e.g. 40,40,120")
    p.add_argument("--time-limit", type=float, help="stop after this many seconds (default 900; 0 = no limit)")
    p.add_argument("--options", help="TOML file of fit options (see docs/fitting.md)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a fit option (repeatable)")
    p.add_argument("--resume", action="store_true", help="continue from OUTDIR/checkpoint.pt")
    p.add_argument("--seed", type=int, help="seed of the built-in target (default 3)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; --batch workers use 1 each)")
    p.add_argument("--batch", metavar="FOLDER_OR_LIST", help="fit every image of a folder (or listed in a text file) into "
                                                            "OUTDIR/<name>/, resumable, with OUTDIR/summary.csv")
    p.add_argument("--workers", type=int, default=1, help="--batch: local processes (default 1)")
    p.add_argument("--ray", metavar="ADDRESS", help="--batch: run the fits as Ray tasks ('local' starts a local Ray)")


def _options_from_args(args):
    from cloudfit.fit.options import FitOptions

    opts = FitOptions.from_toml(args.options) if getattr(args, "options", None) else FitOptions()
    sets = list(getattr(args, "set", None) or [])
    if getattr(args, "solver", None):
        sets.append(f"solver={args.solver}")
        sets.append(f"final_solver={args.solver}")
    if getattr(args, "free", None):
        groups = [g.strip() for g in args.free.split(",") if g.strip()]
        sets.append("free=[" + ",".join(f'"{g}"' for g in groups) + "]")
    if getattr(args, "iters", None):
        try:
            its = [int(x) for x in args.iters.split(",")]
        except ValueError:
            raise CloudfitInputError("bad --iters", key="--iters", expected="comma-separated integers", got=args.iters) from None
        sets.append(f"iters={its}")
        sets.append(f"levels={len(its) - 1}")
    if getattr(args, "time_limit", None) is not None:
        sets.append(f"time_limit_s={float(args.time_limit)}")
    opts = opts.with_overrides(sets)
    if getattr(args, "loss", None):
        terms = {}
        for part in args.loss.split(","):
            k, _, w = part.partition("=")
            try:
                terms[k.strip()] = float(w) if w else 1.0
            except ValueError:
                raise CloudfitInputError("bad --loss", key="--loss", expected="term or term=weight, comma-separated",
                                         got=args.loss) from None
        opts = FitOptions.from_dict({"loss": terms}, base=opts)
    return opts


def fit_command(args) -> int:
    from cloudfit.fit import builtin_target, fit
    from cloudfit.imageio import check_writable

    t0 = time.perf_counter()
    threads = getattr(args, "threads", None)
    if threads is not None:
        if threads < 1:
            raise CloudfitInputError("--threads must be >= 1", key="--threads", expected="a positive integer", got=threads)
        import torch

        torch.set_num_threads(threads)
    opts = _options_from_args(args)
    out = Path(args.output)
    check_writable(out / "report.json", "fit output directory")
    if getattr(args, "batch", None):
        from cloudfit.fit.batch import run_batch

        if args.target or args.scene or args.mask:
            raise CloudfitInputError("--batch takes its targets from the folder or list", key="--batch",
                                     expected="no TARGET, --scene or --mask (put NAME.toml / NAME.mask.png beside NAME.exr)",
                                     got=args.target or args.scene or args.mask)
        if args.workers < 1:
            raise CloudfitInputError("invalid value", key="--workers", expected=">= 1", got=args.workers)
        rows = run_batch(args.batch, out, opts, workers=args.workers, ray_address=args.ray)
        ok = sum(r["exit_code"] == 0 for r in rows)
        print(f"batch: {ok}/{len(rows)} fits succeeded; summary in {out}/summary.csv; total {time.perf_counter() - t0:.1f} s")
        return 0 if ok == len(rows) else 3
    if not args.target:
        if args.scene or args.mask:
            raise CloudfitInputError("--scene/--mask need a TARGET", key="TARGET", expected="a target image", got=None)
        seed = 3 if args.seed is None else args.seed
        _log.info(f"no TARGET: fitting the built-in synthetic target (random 7-ball cloud, seed {seed}, "
              f"64x64, water-cloud optics, full model, known camera and sun)")
        target = builtin_target(seed)
    else:
        from cloudfit.fit.views import load_views

        views = load_views(args.target, scene=args.scene, mask=args.mask, max_size=opts.max_size, kind=args.kind)
        target = views[0] if len(views) == 1 else views
    for t in (target if isinstance(target, list) else [target]):
        print(f"[cloudfit] target {t.path}: {t.kind}, {t.width}x{t.height}, "
              f"cloud {t.cloud_fraction:.1%} of the pixels ({t.info.get('mask', {}).get('method', '')})",
              file=sys.stderr)
    res = fit(target, opts, outdir=out, resume=args.resume, progress=not args.quiet)
    target = target[0] if isinstance(target, list) else target
    print(res.summary())
    if target.truth is not None and res.state is not None:
        t = target.truth
        print(f"truth: g = {t['g']:.4f}, albedo = {t['albedo']:.4f}, {t['n_balls']} balls; "
              f"fit: g = {float(res.state.g):.4f} (error {float(res.state.g) - t['g']:+.4f}), "
              f"albedo = {float(res.state.albedo):.4f}, {res.num_balls} balls")
    grown = [s for s in res.structure if s["action"] in ("grow", "prune")]
    if grown:
        print("structure: " + "; ".join(f"stage {s['stage']} {s['action']} -> {s['now']} balls" for s in grown))
    names = [n for n in ("fitted_scene.toml", "fit.exr", "fit.png", "side_by_side.png", "convergence.png", "report.json")
             if (out / n).is_file()]
    print(f"outputs in {out}/ ({', '.join(names)}); total {time.perf_counter() - t0:.1f} s")
    return res.status.exit_code
