"""Which part of the forward model biases the three-view g? The true cloud and optics of each
three-view target (experiments/fit_multiview_g.py: Mitsuba 3 volpath, 48^2, 2 x 32 spp) rendered by
cloudfit under model variants, scored per view against the Mitsuba image, and the g that each
variant prefers (its g profile).

Per seed and variant (``errors``): for the front, side and towards-sun views the cloud-pixel bias
and relative RMSE on 4x4 blocks against the target's own noise floor (two Mitsuba halves), and the
summed normalised l2 image loss the fit minimises (``fit_multiview_g.view_scores``; the loss on the
target's weighted pixels). Variants change one thing from the fits' last-stage model as it was when
they ran (discrete ordinates n = 4, 6 sky elements, ms_downsample 2, step_voxels 0.5, the bilinear
sweep); each (seed, variant)'s images are kept in out/multiview_model_error/:

    base            the fits' model
    n6, n8          angular resolution of the ordinates
    ds4, ds1        multiple-scattering grid 4x coarser / at the density grid's resolution
    ds1_n6          ms_downsample 1 and n = 6
    step025         ray-march step 0.25 voxel
    sky26           26 sky elements (unused by the ordinates: the sky is their boundary)
    fine_ds2/_ds1   the density refined 2x (trilinear), ms_downsample 2 / 1
    tol5            GMRES tolerance 1e-5
    quad, quad_*    the quadratic sweep (today's default), alone / with ds4, ds1, n = 6

``profile``: for g on a grid around the truth, the extinction scale that minimises the summed image
loss (golden-section search on log scale; the density's shape and the albedo stay true), under the
chosen variants: the minimum is the g the model prefers when the cloud's shape is right. A model
whose profile's minimum sits at the true g does not bias g; the offset is the model's g bias.

    python experiments/multiview_model_error.py errors [seeds] [variants]
    python experiments/multiview_model_error.py profile [seeds] [variants] [half_width] [points]
    python experiments/multiview_model_error.py summary   # the tables of docs/multiple-scattering.md

-> docs/data/multiview_model_error.csv, docs/data/multiview_g_profile.csv (rows merged by seed and
variant). One torch thread per process.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from fit_multiview_g import OUT, VIEW_NAMES, view_scores, write_rows  # noqa: E402

from cloudfit.fsutil import atomic_path  # noqa: E402

BASE = dict(multiple_scattering="discrete_ordinates", ordinates_n=4, sky_elements=6, ms_downsample=2,
            step_voxels=0.5, ordinates_interpolation="linear")
VARIANTS = {
    "base": {},
    "ds4": dict(ms_downsample=4),
    "n6": dict(ordinates_n=6),
    "n8": dict(ordinates_n=8),
    "ds1": dict(ms_downsample=1),
    "step025": dict(step_voxels=0.25),
    "sky26": dict(sky_elements=26),
    "ds1_n6": dict(ms_downsample=1, ordinates_n=6),
    # the density grid refined 2x (trilinear, as Mitsuba reads the grid): the spatial
    # discretisation's convergence (ms_downsample 2 of it = the multiple-scattering grid of ds1)
    "fine_ds2": dict(refine=2),
    "fine_ds1": dict(refine=2, ms_downsample=1),
    "tol5": dict(ordinates_tol=1e-5),
    "quad": dict(ordinates_interpolation="quadratic"),
    "quad_ds4": dict(ordinates_interpolation="quadratic", ms_downsample=4),
    "quad_ds1": dict(ordinates_interpolation="quadratic", ms_downsample=1),
    "quad_n6": dict(ordinates_interpolation="quadratic", ordinates_n=6),
}
ERRORS_CSV = ROOT / "docs" / "data" / "multiview_model_error.csv"
IMAGES = ROOT / "out" / "multiview_model_error"  # (views, H, W, 3) per seed and variant
PROFILE_CSV = ROOT / "docs" / "data" / "multiview_g_profile.csv"


class Seed:
    """One three-view target: its true scene (as a dict, so that g and the extinction can change),
    its views, and the image loss the fit minimises."""

    def __init__(self, seed: int):
        from cloudfit.fit.views import load_views
        from cloudfit.scene import parse_scene

        self.seed, self.dir = seed, OUT / f"seed{seed}"
        self.scene = tomllib.loads((self.dir / "scene.toml").read_text())
        self.truth = json.loads((self.dir / "truth.json").read_text())
        cfg = parse_scene(self.scene)
        self.views = load_views([self.dir / f"view{i}.exr" for i in range(cfg.num_views)], scene=cfg)

    def render(self, variant: dict, g: float | None = None, scale: float = 1.0) -> tuple[list, list]:
        """(per view the (H, W, 3) image, per view the fit's normalised l2 loss) of the true shape
        with g (default the truth's) and the extinction scale times ``scale``."""
        from cloudfit.fit.losses import LevelData, LossFunction
        from cloudfit.scene import build_scene, parse_scene
        from forward.grid import DensityGrid, GridSpec, sample_grid
        from forward.render import render

        sd = json.loads(json.dumps(self.scene))
        if g is not None:
            sd["medium"]["g"] = float(g)
        sd["medium"]["extinction_scale"] = float(sd["medium"]["extinction_scale"]) * scale
        cfg = parse_scene(sd)
        images, losses = [], []
        variant = dict(variant)
        refine = int(variant.pop("refine", 1))
        for v, tg in enumerate(self.views):
            st = build_scene(cfg.view(v))
            settings = dataclasses.replace(st.settings, **{**BASE, **variant})
            density = st.density
            if refine > 1:
                sp = density.spec
                fine = GridSpec(sp.lower, sp.upper, tuple(refine * n for n in sp.shape))
                density = DensityGrid(sample_grid(density.values, sp, fine.voxel_centres(dtype=density.values.dtype),
                                                  padding="border"), fine)
            with torch.no_grad():
                img = render(density, st.medium, st.sun, st.sky, st.camera, settings).radiance
            data = LevelData(torch.as_tensor(tg.image, dtype=img.dtype), torch.as_tensor(tg.weight, dtype=img.dtype),
                             torch.as_tensor(tg.cloud), 0)
            losses.append(float(LossFunction({"l2": 1.0}, data).total(img)))
            images.append(img.double().numpy())
        return images, losses


def errors(seed: Seed, name: str) -> dict:
    t0 = time.perf_counter()
    images, losses = seed.render(VARIANTS[name])
    IMAGES.mkdir(parents=True, exist_ok=True)
    with atomic_path(IMAGES / f"seed{seed.seed}_{name}.npy") as tmp:
        with open(tmp, "wb") as f:
            np.save(f, np.stack(images))
    row = dict(seed=seed.seed, variant=name, g_true=seed.truth["g"], phase=seed.truth["phase"],
               sky=seed.truth["sky"], tau_true=seed.truth["optical_thickness_views"][0], loss=sum(losses),
               seconds=time.perf_counter() - t0)
    for v, img in enumerate(images):
        sc = view_scores(seed.dir, v, img)
        row.update({f"{VIEW_NAMES[v]}_{k}": x for k, x in sc.items()})
    return row


def best_scale(seed: Seed, variant: dict, g: float, start: float, iters: int = 6) -> tuple[float, float, int]:
    """Golden-section search of the summed loss over log(scale) in [log start - 0.4, log start + 0.4]
    -> (scale, loss, evaluations); the bracket is widened once if the minimum sits at its edge."""
    cache: dict[float, float] = {}

    def f(u: float) -> float:
        if u not in cache:
            cache[u] = sum(seed.render(variant, g, math.exp(u))[1])
        return cache[u]

    lo, hi = math.log(start) - 0.4, math.log(start) + 0.4
    for _ in range(2):
        r = (math.sqrt(5.0) - 1.0) / 2.0
        a, b = lo, hi
        c, d = b - r * (b - a), a + r * (b - a)
        for _ in range(iters):
            if f(c) < f(d):
                b, d = d, c
                c = b - r * (b - a)
            else:
                a, c = c, d
                d = a + r * (b - a)
        u = 0.5 * (a + b)
        if lo + 0.05 < u < hi - 0.05:
            break
        lo, hi = u - 0.4, u + 0.4
    return math.exp(u), f(u), len(cache)


def profile(seed: Seed, name: str, half_width: float, points: int) -> list:
    g0 = seed.truth["g"]
    gs = np.linspace(g0 - half_width, min(g0 + half_width, 0.97), points)
    rows = []
    for g in gs:
        t0 = time.perf_counter()
        start = (1.0 - g0) / (1.0 - g)  # similarity: tau (1 - g) kept
        scale, loss, n_eval = best_scale(seed, VARIANTS[name], float(g), start)
        rows.append(dict(seed=seed.seed, variant=name, g_true=g0, g=float(g), scale=scale, loss=loss,
                         evaluations=n_eval, seconds=time.perf_counter() - t0))
        print(json.dumps({k: (round(x, 5) if isinstance(x, float) else x) for k, x in rows[-1].items()}), flush=True)
    # the preferred g: the vertex of the parabola through the lowest point and its neighbours
    k = int(np.argmin([r["loss"] for r in rows]))
    k = min(max(k, 1), len(rows) - 2)
    x, y = gs[k - 1:k + 2], [r["loss"] for r in rows[k - 1:k + 2]]
    a, b, _ = np.polyfit(x, y, 2)
    g_min = float(-b / (2 * a)) if a > 0 else float(gs[int(np.argmin([r["loss"] for r in rows]))])
    for r in rows:
        r["g_preferred"] = g_min
    print(f"seed {seed.seed} {name}: preferred g {g_min:.3f} (true {g0:.3f}, offset {g_min - g0:+.3f})", flush=True)
    return rows


def merge(path: Path, rows: list, keys: tuple) -> None:
    """Write ``rows`` into the CSV at ``path``, replacing earlier rows with the same ``keys``."""
    old: list = []
    if path.is_file():
        with open(path, newline="") as f:
            old = list(csv.DictReader(f))
    new_keys = {tuple(str(r[k]) for k in keys) for r in rows}
    write_rows(path, [r for r in old if tuple(r[k] for k in keys) not in new_keys] + rows)


def summary() -> None:
    """Markdown tables from the CSVs: per variant and seed the three views' bias and 4x4 RMSE (the
    target's noise floor in the header), and per variant the profiles' preferred g."""
    with open(ERRORS_CSV, newline="") as f:
        rows = list(csv.DictReader(f))
    seeds = sorted({int(r["seed"]) for r in rows})
    by = {(r["variant"], int(r["seed"])): r for r in rows}
    print("| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | mean RMSE |")
    print("|---|" + "---|" * (len(seeds) + 1))
    floor = [by[("base", s)] for s in seeds]
    print("| noise floor | " + " | ".join("/".join(f"{float(r[f'{n}_floor_4x4']):.3f}" for n in VIEW_NAMES)
                                        for r in floor) + " | |")
    for name in VARIANTS:
        cells, rm = [], []
        for s in seeds:
            r = by.get((name, s))
            if r is None:
                cells.append("")
                continue
            cells.append(" / ".join(f"{float(r[f'{n}_bias']):+.3f} ({float(r[f'{n}_rmse_4x4']):.3f})" for n in VIEW_NAMES))
            rm.append(np.mean([float(r[f"{n}_rmse_4x4"]) for n in VIEW_NAMES]))
        if rm:
            print(f"| {name} | " + " | ".join(cells) + f" | {np.mean(rm):.3f} ({len(rm)} seeds) |")
    if PROFILE_CSV.is_file():
        with open(PROFILE_CSV, newline="") as f:
            prof = list(csv.DictReader(f))
        print()
        for name in VARIANTS:
            got = {int(r["seed"]): r for r in prof if r["variant"] == name}
            if got:
                print(f"{name}: " + ", ".join(
                    f"seed {k} {float(r['g_preferred']) - float(r['g_true']):+.3f}" for k, r in sorted(got.items())))


def main() -> None:
    torch.set_num_threads(1)
    cmd = sys.argv[1]
    if cmd == "summary":
        summary()
        return
    seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 else [1, 3, 5, 6, 7, 8]
    names = sys.argv[3].split(",") if len(sys.argv) > 3 else list(VARIANTS)
    for s in seeds:
        sd = Seed(s)
        if cmd == "errors":
            rows = []
            for name in names:
                rows.append(errors(sd, name))
                r = rows[-1]
                print(f"seed {s} {name:8s} loss {r['loss']:.4f} " + " ".join(
                    f"{n}: bias {r[f'{n}_bias']:+.3f} rmse {r[f'{n}_rmse_4x4']:.3f}/{r[f'{n}_floor_4x4']:.3f}"
                    for n in VIEW_NAMES) + f" ({r['seconds']:.0f} s)", flush=True)
            merge(ERRORS_CSV, rows, ("seed", "variant"))
        elif cmd == "profile":
            hw = float(sys.argv[4]) if len(sys.argv) > 4 else 0.1
            pts = int(sys.argv[5]) if len(sys.argv) > 5 else 5
            for name in names:
                merge(PROFILE_CSV, profile(sd, name, hw, pts), ("seed", "variant", "g"))
        else:
            raise SystemExit(f"unknown command {cmd!r}: expected errors or profile")


if __name__ == "__main__":
    main()
