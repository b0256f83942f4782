"""Where each multiple-scattering method fails, on slabs (issue 3).

Renderer (forward.render on a laterally wide slab grid, 1 km thick, h = 1/16 km, 6 x 6 km (a 3 km
slab's edges moved transmission errors by up to 7 points at this sun; doubling 6 km changed a
tau-10 slab's T0 by 0.6 points); default ms_downsample = 2, pattern size 11, r = 0.8) against the exact slab Monte Carlo
(forward.montecarlo.slab_radiance, all orders). Sun at 60 deg zenith. Views (propagation direction of
the light reaching the camera, mu > 0 reflected) give scattering ("phase") angles 5, 30, 60, 120 deg
in transmission and 90, 150, 180 deg in reflection.

Sweeps: one at a time around the base (tau 10, HG g 0.85, albedo 0.99): tau in (0.5 .. 100), g in
(0.5, 0.7, 0.85, 0.95), albedo in (0.9, 0.99, 0.999, 0.99999); the tau sweep over all views is the
2-D map tau x phase angle. Methods: none (single only), reference_pattern (orders <= 3),
diffusion, reference_pattern+diffusion, discrete ordinates n = 4 and n = 8, auto. The error is
(renderer - MC) / MC of the total sun radiance of the centre pixel; also the MC's per-order fractions (paper's claim check).

Usage: OMP_NUM_THREADS=1 python experiments/ms_failure_maps.py [run|rerender|rerender_auto|plot|tables]
(rerender: recompute the renderer's columns against the stored MC after a renderer change;
rerender_auto: auto's columns only)
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from forward.camera import PinholeCamera  # noqa: E402
from forward.grid import slab_grid  # noqa: E402
from forward.lights import ConstantSky, Medium, Sun  # noqa: E402
from forward.montecarlo import slab_radiance  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

CSV = os.path.join(ROOT, "docs", "data", "ms_failure_maps.csv")
PNG = os.path.join(ROOT, "docs", "img", "ms_failure_map.png")
SUN_ZENITH = 60.0
# (name, mu, phi) in slab_radiance's convention (propagation direction, phi relative to the beam)
VIEWS = [("T5", -math.cos(math.radians(55)), 0.0), ("T30", -math.cos(math.radians(30)), 0.0),
         ("T60", -1.0, 0.0), ("R90", math.cos(math.radians(30)), 0.0),
         ("R150", math.cos(math.radians(30)), math.pi), ("R180", 0.5, math.pi)]
TAUS = [0.5, 1, 2, 5, 10, 20, 50, 100]
GS = [0.5, 0.7, 0.85, 0.95]
ALBEDOS = [0.9, 0.99, 0.999, 0.99999]
BASE = dict(tau=10.0, g=0.85, albedo=0.99)
METHODS = ["none", "reference_pattern", "diffusion", "reference_pattern+diffusion", "ordinates n=4", "ordinates n=8",
           "auto"]
SLAB_HALF_WIDTH = 3.0  # km


def sun():
    sz = math.radians(SUN_ZENITH)
    return Sun(torch.tensor([math.sin(sz), 0.0, math.cos(sz)]), torch.ones(3))


def camera_for(mu, phi):
    """Camera looking at the slab centre so that the light reaching it propagates along (mu, phi) in
    slab_radiance's convention (the renderer's sun beam propagates towards -x, azimuth pi)."""
    s = math.sqrt(max(0.0, 1 - mu * mu))
    dv = torch.tensor([s * math.cos(phi + math.pi), s * math.sin(phi + math.pi), mu])
    c = torch.tensor([0.0, 0.0, 0.5])
    up = torch.tensor([0.0, 1.0, 0.0]) if abs(float(dv[1])) < 0.9 else torch.tensor([1.0, 0.0, 0.0])
    return PinholeCamera(c + 4 * dv, c, up, 2.0, 3, 3)


def scattering_angle(mu, phi):
    mu0 = math.cos(math.radians(SUN_ZENITH))
    d0 = (math.sqrt(1 - mu0 * mu0), 0.0, -mu0)
    s = math.sqrt(max(0.0, 1 - mu * mu))
    v = (s * math.cos(phi), s * math.sin(phi), mu)
    return math.degrees(math.acos(max(-1.0, min(1.0, sum(a * b for a, b in zip(d0, v, strict=True))))))


def renderer_values(tau, g, albedo, mu, phi, grid, ms_downsample=2, **kw):
    """Centre-pixel sun radiance per component for the methods; auto's choice."""
    med = Medium(tau, albedo, g, "henyey_greenstein", 0.0)
    cam = camera_for(mu, phi)
    sky = ConstantSky(torch.zeros(3))

    def go(m, **extra):
        st = RenderSettings(multiple_scattering=m, ms_downsample=ms_downsample, **kw, **extra)
        r = render(grid, med, sun(), sky, cam, st)
        return {k: float(x[1, 1].mean()) for k, x in r.components.items() if k.startswith("sun_")}, r.info

    hy, _ = go("reference_pattern+diffusion")
    au, ia = go("auto")
    out = dict(single=hy["sun_single"], o2=hy.get("sun_order2", 0.0), o3=hy.get("sun_order3", 0.0),
               beyond=hy.get("sun_beyond_3rd", 0.0), chosen=ia.get("chosen"),
               estimated_error=ia["auto"]["estimated_error"].get(ia.get("chosen"), float("nan")))
    d, _ = go("diffusion")
    out["diff"] = d["sun_diffusion"]
    for n in (4, 8):
        do, _ = go("discrete_ordinates", ordinates_n=n)
        out[f"ordinates n={n}"] = sum(do.values())
    s1, o2, o3, b = out["single"], out["o2"], out["o3"], out["beyond"]
    out["none"] = s1
    out["reference_pattern"] = s1 + o2 + o3
    out["diffusion"] = s1 + out["diff"]
    out["reference_pattern+diffusion"] = s1 + o2 + o3 + b
    out["auto"] = sum(au.values())  # every sun component of what auto chose (render.tolerance 0.05)
    return out


def run():
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    grid = slab_grid(half=SLAB_HALF_WIDTH)
    cases = [("tau", dict(BASE, tau=float(t))) for t in (10, 2, 50, 0.5, 1, 5, 20, 100)]
    cases += [("g", dict(BASE, g=g)) for g in (0.5, 0.95, 0.7)]
    cases += [("albedo", dict(BASE, albedo=a)) for a in (0.9, 0.99999, 0.999)]
    rows = []
    if os.path.exists(CSV) and "--resume" in sys.argv:  # keep the cases already measured
        rows = list(csv.DictReader(open(CSV)))
    done = {(r["sweep"], float(r["tau"]), float(r["g"]), float(r["albedo"])) for r in rows}
    cases = [(sw, c) for sw, c in cases if (sw, c["tau"], c["g"], c["albedo"]) not in done]
    mu0 = math.cos(math.radians(SUN_ZENITH))
    for sweep, c in cases:
        t0 = time.perf_counter()
        n_ph = 50_000 if c["tau"] >= 50 or c["albedo"] > 0.999 else (100_000 if c["tau"] >= 20 else 200_000)
        mc = slab_radiance(c["tau"], c["albedo"], c["g"], "henyey_greenstein", mu0, [v[1] for v in VIEWS],
                           [v[2] for v in VIEWS], n_photons=n_ph, seed=7, max_order=4)
        t_mc = time.perf_counter() - t0
        po, pe = mc["radiance_per_order"], mc["radiance_per_order_stderr"]
        for i, (name, mu, phi) in enumerate(VIEWS):
            if c["tau"] >= 50 and name == "T5" and False:
                continue
            r = renderer_values(c["tau"], c["g"], c["albedo"], mu, phi, grid)
            tot = float(po[:, i].sum())
            row = dict(sweep=sweep, tau=c["tau"], g=c["g"], albedo=c["albedo"], view=name,
                       scattering_angle_deg=round(scattering_angle(mu, phi), 1),
                       mc_total=tot, mc_stderr=float(mc["radiance_stderr"][i]),
                       mc_o1=float(po[1, i]), mc_o2=float(po[2, i]), mc_o3=float(po[3, i]), mc_o4plus=float(po[4, i]),
                       mc_o2_err=float(pe[2, i]), mc_o3_err=float(pe[3, i]),
                       f2=float(po[2, i]) / tot, f3=float(po[3, i]) / tot,
                       ren_single=r["single"], ren_o2=r["o2"], ren_o3=r["o3"], ren_beyond=r["beyond"],
                       ren_diffusion=r["diff"], auto_chose=r["chosen"], auto_estimated_error=r["estimated_error"])
            for m in METHODS:
                row[f"err_{m}"] = (r[m] - tot) / tot
            row["err_o1"] = (r["single"] - float(po[1, i])) / float(po[1, i])
            row["err_o2"] = (r["o2"] - float(po[2, i])) / float(po[2, i])
            row["err_o3"] = (r["o3"] - float(po[3, i])) / float(po[3, i])
            rows.append(row)
        print(sweep, c, f"mc {t_mc:.1f}s total {time.perf_counter() - t0:.1f}s", flush=True)
        write(rows)


def rerender():
    """Recompute the renderer's columns of every stored row against its stored MC (after a change
    to the renderer; the MC columns are kept: they do not depend on the renderer)."""
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    grid = slab_grid(half=SLAB_HALF_WIDTH)
    rows = list(csv.DictReader(open(CSV)))
    views = {v[0]: v for v in VIEWS}
    cache = {}
    for row in rows:
        tau, g, albedo = float(row["tau"]), float(row["g"]), float(row["albedo"])
        _, mu, phi = views[row["view"]]
        key = (tau, g, albedo, row["view"])
        r = cache.get(key) or renderer_values(tau, g, albedo, mu, phi, grid)
        cache[key] = r
        tot = float(row["mc_total"])
        row.pop("auto_share_beyond", None)  # the first wave's auto; now auto_estimated_error
        row.update(ren_single=r["single"], ren_o2=r["o2"], ren_o3=r["o3"], ren_beyond=r["beyond"],
                   ren_diffusion=r["diff"], auto_chose=r["chosen"], auto_estimated_error=r["estimated_error"])
        for m in METHODS:
            row[f"err_{m}"] = (r[m] - tot) / tot
        for o, k in ((1, "single"), (2, "o2"), (3, "o3")):
            row[f"err_o{o}"] = (r[k] - float(row[f"mc_o{o}"])) / float(row[f"mc_o{o}"])
        print(row["sweep"], tau, row["view"], " ".join(f"{m}={100 * row[f'err_{m}']:+.0f}%" for m in METHODS),
              flush=True)
    write([{k: _num(v) for k, v in r.items()} for r in rows])


def rerender_auto():
    """Recompute only auto's columns (after a change to forward/auto.py alone)."""
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    grid = slab_grid(half=SLAB_HALF_WIDTH)
    rows = list(csv.DictReader(open(CSV)))
    views = {v[0]: v for v in VIEWS}
    for row in rows:
        tau, g, albedo = float(row["tau"]), float(row["g"]), float(row["albedo"])
        _, mu, phi = views[row["view"]]
        r = render(grid, Medium(tau, albedo, g, "henyey_greenstein", 0.0), sun(), ConstantSky(torch.zeros(3)),
                   camera_for(mu, phi), RenderSettings(multiple_scattering="auto", ms_downsample=2))
        info = r.info["auto"]
        total = sum(float(x[1, 1].mean()) for k, x in r.components.items() if k.startswith("sun_"))
        row.update(auto_chose=info["chosen"], auto_estimated_error=info["estimated_error"].get(info["chosen"]),
                   err_auto=(total - float(row["mc_total"])) / float(row["mc_total"]))
        print(row["sweep"], tau, row["view"], info["chosen"], f"{100 * row['err_auto']:+.0f}%", flush=True)
    write([{k: _num(v) for k, v in r.items()} for r in rows])


def tables():
    """Print the Markdown tables of docs/multiple-scattering.md from the CSV."""
    rows = list(csv.DictReader(open(CSV)))
    views = [v[0] for v in VIEWS]
    taus = sorted({float(r["tau"]) for r in rows if r["sweep"] == "tau"})
    def case_rows(sel):
        out = []
        for r in rows:
            if sel(r):
                key = f"tau {float(r['tau']):g}" if r["sweep"] == "tau" else f"{r['sweep']} {float(r[r['sweep']]):g}"
                out.append((key, r))
        return out

    tau_rows = case_rows(lambda r: r["sweep"] == "tau")
    tau_rows.sort(key=lambda kr: float(kr[1]["tau"]))
    other_rows = case_rows(lambda r: r["sweep"] in ("g", "albedo"))
    other_rows.sort(key=lambda kr: (kr[1]["sweep"], float(kr[1][kr[1]["sweep"]])))
    for title, sel_rows in (("", tau_rows), (" (tau 10; g and albedo one at a time)", other_rows)):
        if not sel_rows:
            continue
        for m in METHODS:
            print(f"\n{m}: signed error (%) of the total{title}\n\n| case | " + " | ".join(views) + " |\n|---|"
                  + "---|" * len(views))
            keys = list(dict.fromkeys(k for k, _ in sel_rows))
            for key in keys:
                d = {r["view"]: r for k, r in sel_rows if k == key}
                cells = []
                for v in views:
                    c = f"{100 * float(d[v][f'err_{m}']):+.0f}"
                    if m == "auto":
                        c += " " + str(d[v]["auto_chose"]).replace("discrete_ordinates ", "")
                    cells.append(c)
                print(f"| {key} | " + " | ".join(cells) + " |")
    print("\nper order (pattern o2, o3 errors %, MC fractions f2, f3 %):\n")
    print("| tau | view | angle | f2 | f3 | err o1 | err o2 | err o3 |\n|---|---|---|---|---|---|---|---|")
    for tau in taus:
        for v in views:
            r = [x for x in rows if x["sweep"] == "tau" and float(x["tau"]) == tau and x["view"] == v][0]

            def pc(k, r=r):
                e = 100 * float(r[k])
                return f"{e:+.0f}" if abs(e) < 1e4 else f"{e / 100:+.1e}x"

            print(f"| {tau:g} | {v} | {float(r['scattering_angle_deg']):.0f} | {100 * float(r['f2']):.1f} | "
                  f"{100 * float(r['f3']):.1f} | {pc('err_o1')} | {pc('err_o2')} | {pc('err_o3')} |")


def write(rows):
    os.makedirs(os.path.dirname(CSV), exist_ok=True)
    with open(CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})


def _num(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


def plot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap

    rows = list(csv.DictReader(open(CSV)))
    views = [v[0] for v in VIEWS]
    cmap = ListedColormap(["#3a923a", "#f2c12e", "#d43d2a"])
    norm = BoundaryNorm([0, 0.05, 0.2, 1e9], 3)
    fig, axes = plt.subplots(2, len(METHODS), figsize=(3 * len(METHODS), 6.6), dpi=80)
    for j, m in enumerate(METHODS):
        for k, (sweep, vals, _key) in enumerate([("tau", TAUS, "tau"), (None, None, None)]):
            ax = axes[k, j]
            if sweep == "tau":
                ys = [str(float(v)) for v in vals]
                sel = [r for r in rows if r["sweep"] == "tau"]
                ylab = [f"tau {float(v):g}" for v in vals]
                keyf = lambda r: str(float(r["tau"]))  # noqa: E731
            else:
                sel = [r for r in rows if r["sweep"] in ("g", "albedo")]
                ys = list(dict.fromkeys(f"{r['sweep']} {float(r[r['sweep']]):g}" for r in sel))
                ylab = ys
                keyf = lambda r: f"{r['sweep']} {float(r[r['sweep']]):g}"  # noqa: E731
            Z = torch.full((len(ys), len(views)), float("nan"))
            for r in sel:
                if keyf(r) in ys:
                    Z[ys.index(keyf(r)), views.index(r["view"])] = abs(float(r[f"err_{m}"]))
            ax.imshow(Z.numpy(), cmap=cmap, norm=norm, aspect="auto", origin="lower")
            for a in range(Z.shape[0]):
                for b in range(Z.shape[1]):
                    if not math.isnan(float(Z[a, b])):
                        e = [float(r[f"err_{m}"]) for r in sel if keyf(r) == ys[a] and r["view"] == views[b]][0]
                        ax.text(b, a, f"{100 * e:+.0f}" if abs(e) < 9.995 else f"{e:+.0f}x", ha="center",
                                va="center", fontsize=6)
            ax.set_xticks(range(len(views)))
            ang = {r["view"]: r["scattering_angle_deg"] for r in rows}
            ax.set_xticklabels([f"{v}\n{float(ang[v]):.0f}°" for v in views], fontsize=6)
            ax.set_yticks(range(len(ys)))
            ax.set_yticklabels(ylab if j == 0 else [], fontsize=7)
            if k == 0:
                ax.set_title(m, fontsize=9)
    fig.suptitle("Slab, sun 60° zenith: |error| of total sun radiance vs MC (green < 5 %, yellow 5-20 %, red > 20 %; "
                 "numbers = signed %); top: tau sweep (g 0.85, albedo 0.99), bottom: g / albedo sweeps at tau 10",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(PNG)
    print(PNG, os.path.getsize(PNG))


if __name__ == "__main__":
    modes = {"run": run, "plot": plot, "rerender": rerender, "rerender_auto": rerender_auto, "tables": tables}
    modes[sys.argv[1] if len(sys.argv) > 1 else "run"]()
