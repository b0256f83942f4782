"""Speed vs accuracy of the multiple-scattering methods on the built-in cumulus (issue 3).

Stage "mc": Monte Carlo reference (forward.montecarlo.render_reference) of the cumulus (96^3 grid,
black sky, sun only) at W x W pixels, in batches of `spp` paths per pixel with seeds seed0 + b; every
batch is saved so that the MC at increasing spp can be compared with the full estimate.

Stage "render": the renderer's configurations (families: orders, pattern ratio r, n1, pattern size,
ms_downsample, grid resolution), each timed (wall time of render(), 2 threads, after a warm-up) and
compared on 4x4-pixel block averages with the MC, over the blocks whose MC alpha > 0.5:

    rel_rmse = sqrt(mean_b (R_b - M_b)^2) / mean_b M_b,
    mc_floor = sqrt(mean_b se_b^2) / mean_b M_b          (the MC's own standard error, same metric)

Stage "timing": full forward (auto + 26 sky elements, atmosphere-free constant sky of the preset) and
forward+backward at 96^3 / 128^2 for the issue's targets.

Stage "fov": error of the central-ray view direction at the edges of 20 and 60 deg images.

Stage "plot": docs/data/ms_speed_accuracy.csv -> docs/img/ms_speed_accuracy.png.

Usage (1 torch thread by default, --threads N):
  python experiments/ms_speed_accuracy.py mc --W 32 --batches 12 --spp 64 --seed0 1000 --out /tmp/mc_a.pt
  python experiments/ms_speed_accuracy.py render --mc /tmp/mc_a.pt,/tmp/mc_b.pt
  python experiments/ms_speed_accuracy.py timing
  python experiments/ms_speed_accuracy.py plot
"""

from __future__ import annotations

import argparse
import copy
import csv
import math
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from cloudfit.presets import preset  # noqa: E402
from cloudfit.scene import build_scene, parse_scene  # noqa: E402
from forward.lights import ConstantSky  # noqa: E402
from forward.render import RenderSettings, render  # noqa: E402

CSV = os.path.join(ROOT, "docs", "data", "ms_speed_accuracy.csv")
PNG = os.path.join(ROOT, "docs", "img", "ms_speed_accuracy.png")
FOV_CSV = os.path.join(ROOT, "docs", "data", "ms_fov.csv")
BLOCK = 4


def scene(res=96, W=32, fov=None, position=None):
    c = copy.deepcopy(preset("cumulus"))
    c["density"]["resolution"] = res
    c["camera"]["width"] = W
    c["camera"]["height"] = W
    if fov is not None:
        c["camera"]["fov_deg"] = fov
    if position is not None:
        c["camera"]["position"] = position
    return build_scene(parse_scene(c))


def stage_mc(a):
    from forward.montecarlo import MonteCarloSettings, render_reference

    S = scene(96, a.W)
    sky = ConstantSky(torch.zeros(3))
    batches, times = [], []
    for b in range(a.batches):
        t = time.perf_counter()
        r = render_reference(S.density, S.medium, S.sun, sky, S.camera,
                             MonteCarloSettings(samples_per_pixel=a.spp, max_order=4, seed=a.seed0 + b))
        times.append(time.perf_counter() - t)
        batches.append(r.radiance.float())
        torch.save(dict(batches=torch.stack(batches), times=times, alpha=1 - r.transmittance.float(), spp=a.spp,
                        per_order=r.per_order.float()), a.out)
        print(b, times[-1], flush=True)


def blocks(img, b=None):
    """(H, W, 3) -> (H/B, W/B) block means of the channel mean."""
    b = b or BLOCK
    x = img.float().mean(-1)
    H, W = x.shape
    return x.reshape(H // b, b, W // b, b).mean((1, 3))


def load_mc(paths):
    bs, times, spp, alpha = [], [], None, None
    for p in paths:
        d = torch.load(p)
        bs.append(d["batches"])
        times += list(d["times"])
        spp, alpha = d["spp"], d["alpha"]
    B = torch.cat(bs)  # (nb, H, W, 3)
    return B, times, spp, alpha


def metric(R, M, se, mask):
    d = (R - M)[mask]
    m = M[mask].mean()
    return float(d.pow(2).mean().sqrt() / m), float(se[mask].pow(2).mean().sqrt() / m)


def configs():
    base = dict(multiple_scattering="reference_pattern+diffusion")
    out = [
        ("orders", "single only", 96, dict(multiple_scattering="none")),
        ("orders", "+2nd (pattern, max_order=2)", 96, dict(multiple_scattering="reference_pattern", max_order=2)),
        ("orders", "+3rd (reference_pattern)", 96, dict(multiple_scattering="reference_pattern")),
        ("orders", "reference_pattern+diffusion", 96, base),
        ("orders", "diffusion", 96, dict(multiple_scattering="diffusion")),
        ("orders", "auto", 96, dict(multiple_scattering="auto")),
    ]
    for r in (0.5, 0.95):
        out.append(("ratio r (hybrid)", f"r={r}", 96, dict(base, pattern_ratio=r)))
    for n1 in (50, 200):
        out.append(("n1 (hybrid)", f"n1={n1}", 96, dict(base, pattern_paths=n1)))
    for r in (0.5, 0.95):
        out.append(("ratio r (pattern only)", f"r={r}", 96, dict(multiple_scattering="reference_pattern", pattern_ratio=r)))
    for n1 in (50, 200):
        out.append(("n1 (pattern only)", f"n1={n1}", 96, dict(multiple_scattering="reference_pattern", pattern_paths=n1)))
    for size in (7, 15):
        out.append(("pattern size (hybrid)", f"size={size}", 96, dict(base, pattern_size=size)))
    for res in (48, 64):
        out.append(("grid resolution (hybrid)", f"res={res}", res, base))
    for ds in (4, 1):  # ds = 1 last: by far the slowest
        out.append(("ms_downsample (hybrid)", f"ds={ds}", 96, dict(base, ms_downsample=ds)))
    return out


def stage_render(a):
    torch.set_num_threads(ARGS.threads)
    B, mc_times, spp, alpha = load_mc(a.mc.split(","))
    nb, H, W, _ = B.shape
    Bb = torch.stack([blocks(b) for b in B])  # (nb, h, w)
    M = Bb.mean(0)
    se = Bb.std(0) / math.sqrt(nb)
    mask = blocks(alpha[..., None].expand(-1, -1, 3)) > 0.5
    # 8x8 blocks: a lower MC noise floor on fewer blocks
    Bb8 = torch.stack([blocks(b, 8) for b in B])
    M8, se8 = Bb8.mean(0), Bb8.std(0) / math.sqrt(nb)
    mask8 = blocks(alpha[..., None].expand(-1, -1, 3), 8) > 0.5
    images = {}
    rows = []
    # MC at increasing spp (first k batches) vs the all-batch estimate; the subset is part of the
    # reference, so the error is that of k batches against nb (expected ~ sqrt(1/k - 1/nb) x per-batch)
    per_batch_t = sum(mc_times) / len(mc_times)
    k = 1
    while k < nb:
        Mk = Bb[:k].mean(0)
        e, _ = metric(Mk, M, se, mask)
        # unbiased estimate of Mk's error against the converged image: the per-block variance of a
        # k-batch mean, sqrt(1/k) x per-batch std (independent of the reference's own noise)
        exp_err = float((Bb.std(0)[mask].pow(2).mean() / k).sqrt() / M[mask].mean())
        rows.append(dict(family="Monte Carlo", label=f"MC {k * spp} spp", res=96, time_s=k * per_batch_t,
                         rel_rmse=exp_err, mc_floor=float(se[mask].pow(2).mean().sqrt() / M[mask].mean()),
                         rel_rmse_8x8=float((Bb8.std(0)[mask8].pow(2).mean() / k).sqrt() / M8[mask8].mean()),
                         mc_floor_8x8=float(se8[mask8].pow(2).mean().sqrt() / M8[mask8].mean()),
                         note=f"vs {nb * spp}-spp MC: {e:.4f} (correlated subset); rel_rmse = predicted from batch variance"))
        k *= 2
    scenes = {}
    todo = configs()
    if a.families:
        todo = [c for c in todo if any(c[0].startswith(f) for f in a.families.split(","))
                and c[1] not in a.skip.split(",")]
        rows = []  # MC rows come with the full run
    for fam, label, res, kw in todo:
        if res not in scenes:  # noqa: SIM401
            scenes[res] = scene(res, W)
        S = scenes[res]
        sky = ConstantSky(torch.zeros(3))
        st = RenderSettings(**kw)
        hull = S.ray_hull()
        if not scenes.get("warm"):
            render(S.density, S.medium, S.sun, sky, S.camera, st, hull)  # warm-up (imports, allocator)
            scenes["warm"] = True
        ts = []
        for _ in range(a.repeat):
            t = time.perf_counter()
            out = render(S.density, S.medium, S.sun, sky, S.camera, st, hull)
            ts.append(time.perf_counter() - t)
        R = blocks(out.radiance)
        e, fl = metric(R, M, se, mask)
        e8, fl8 = metric(blocks(out.radiance, 8), M8, se8, mask8)
        images[label + f" ({fam})"] = out.radiance.float()
        comp = {k2: float(blocks(v)[mask].mean() / M[mask].mean()) for k2, v in out.components.items()
                if k2.startswith("sun_")}
        info = out.info
        note = "; ".join(f"{k2}/MC={v:.3f}" for k2, v in comp.items())
        if "chosen" in info:
            note += f"; auto chose {info['chosen']} (share beyond 3rd {info['estimated_share_beyond_3rd_order']:.3f})"
        if "pattern" in info:
            p = info["pattern"]
            note += f"; kept2={p['kept2']}/{p['paths2']}, kept3={p.get('kept3')}, adaptive={p.get('adaptive_size')}"
        bias = float((R - M)[mask].mean() / M[mask].mean())
        rows.append(dict(family=fam, label=label, res=res, time_s=min(ts), rel_rmse=e, mc_floor=fl,
                         rel_rmse_8x8=e8, mc_floor_8x8=fl8, note=f"mean bias {bias:+.3f}; " + note))
        print(rows[-1], flush=True)
        write_csv(rows, images, B, alpha)
    print("MC", nb * spp, "spp; per-batch time", per_batch_t, "blocks", int(mask.sum()), int(mask8.sum()))


def write_csv(rows, images, B, alpha, path=None):
    path = path or ARGS.csv
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["family", "label", "res", "time_s", "rel_rmse", "mc_floor", "rel_rmse_8x8",
                                          "mc_floor_8x8", "block", "image", "note"])
        w.writeheader()
        for r in rows:
            r = dict(r, block=BLOCK, image=f"{alpha.shape[1]}x{alpha.shape[0]}")
            w.writerow({k2: (f"{v:.5g}" if isinstance(v, float) else v) for k2, v in r.items()})
    if ARGS.images:  # the rendered images and the MC mean, for inspection (not kept in docs/)
        torch.save(dict(images=images, mc=B.mean(0), alpha=alpha), ARGS.images)


def stage_timing(a):
    """96^3 / 128^2, preset sky (constant), auto + 26 sky elements: forward, forward+backward."""
    torch.set_num_threads(ARGS.threads)
    from forward.grid import DensityGrid
    from forward.metaballs import voxelize_metaballs

    S = scene(96, 128)
    hull = S.ray_hull()
    # warm-up (imports, allocator, the sky tables): not part of a render's cost in a fit or a dataset
    render(S.density, S.medium, S.sun, S.sky, S.camera, RenderSettings(multiple_scattering="auto", sky_elements=26), hull)
    for method in ("diffusion", "auto"):
        for sky_k in (26,):
            st = RenderSettings(multiple_scattering=method, sky_elements=sky_k)
            for backward in (True,):
                c, r, dens = S.metaballs
                c = c.clone().requires_grad_(backward)
                t = time.perf_counter()
                grid = DensityGrid(voxelize_metaballs(c, r, dens, S.density.spec), S.density.spec)
                out = render(grid, S.medium, S.sun, S.sky, S.camera, st, hull)
                t_fwd = time.perf_counter() - t
                if backward:
                    out.radiance.mean().backward()
                dt = time.perf_counter() - t
                print(dict(method=method, sky_elements=sky_k, forward_s=round(t_fwd, 2), forward_backward_s=round(dt, 2),
                           load=os.getloadavg(),
                           stages={k: round(v, 2) for k, v in out.timings.items()}, chosen=out.info.get("chosen")),
                      flush=True)


def stage_fov(a):
    """Error of the central-ray view direction: for pixels of a wide-angle image, compare the
    orders >= 2 with those of a narrow (2 deg, 3x3) camera at the same position whose central ray is
    that pixel's ray (so its pattern and diffusion flux use the right view direction). First order is
    exact per ray in both. Grid 48^3, ms_downsample 2, hybrid and diffusion."""
    torch.set_num_threads(ARGS.threads)
    from forward.camera import PinholeCamera

    sky = ConstantSky(torch.zeros(3))
    rows = []
    for fov, dist in ((20.0, 9.1), (60.0, 2.9)):
        pos = [0.0, -dist, 1.2]
        S = scene(48, 32, fov=fov, position=pos)
        cam = S.camera
        o, d = cam.generate_rays()
        for method, keys in (("reference_pattern", ("sun_order2", "sun_order3")),
                             ("reference_pattern+diffusion", ("sun_order2", "sun_order3", "sun_beyond_3rd")),
                             ("diffusion", ("sun_diffusion",))):
            wide = render(S.density, S.medium, S.sun, sky, cam, RenderSettings(multiple_scattering=method))
            ms_w = sum(wide.components[k] for k in keys).mean(-1)
            alpha = wide.alpha
            # the centre and the cloud pixels (alpha > 0.9) farthest off-axis to the left, right and top
            ii, jj = torch.meshgrid(torch.arange(32), torch.arange(32), indexing="ij")
            ok = alpha > 0.9
            picks = [(16, 16)]
            for score in (-jj, jj, -ii):
                sc = torch.where(ok, score.float(), torch.tensor(-1e9))
                k = int(sc.argmax())
                picks.append((k // 32, k % 32))
            for (i, j) in picks:
                if float(alpha[i, j]) < 0.5:
                    print(dict(fov=fov, method=method, pixel=(i, j), note="alpha < 0.5, skipped"), flush=True)
                    continue
                dd = d[i, j]
                narrow = PinholeCamera(cam.position, cam.position + dd, cam.up, 2.0, 3, 3)
                nr = render(S.density, S.medium, S.sun, sky, narrow, RenderSettings(multiple_scattering=method))
                ms_n = sum(nr.components[k] for k in keys).mean(-1)[1, 1]
                tot_n = sum(v for k, v in nr.components.items() if k.startswith("sun_")).mean(-1)[1, 1]
                view_c = (cam.look_at - cam.position) / (cam.look_at - cam.position).norm()
                ang = math.degrees(math.acos(float((dd / dd.norm() * view_c).sum().clamp(-1, 1))))
                rows.append(dict(fov=fov, method=method, pixel=f"{i},{j}", off_axis_deg=round(ang, 1),
                                 ms_wide=float(ms_w[i, j]), ms_exact_dir=float(ms_n),
                                 ms_rel_err=round(float(ms_w[i, j] / ms_n - 1), 4),
                                 total_rel_err=round(float((ms_w[i, j] - ms_n) / tot_n), 4)))
                print(rows[-1], flush=True)
    with open(FOV_CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def stage_plot(a):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(CSV)))
    for extra in a.mc.split(","):  # --mc here: extra CSVs to merge into the main one (parallel runs)
        if extra.endswith(".csv") and os.path.exists(extra):
            rows += list(csv.DictReader(open(extra)))
    fams = list(dict.fromkeys(r["family"] for r in rows))
    markers = "os^vD<>pPX*h"
    fig, ax = plt.subplots(figsize=(8, 5.2), dpi=90)
    for i, fam in enumerate(fams):
        rr = [r for r in rows if r["family"] == fam]
        x = [float(r["time_s"]) for r in rr]
        y = [float(r["rel_rmse"]) for r in rr]
        ax.plot(x, y, markers[i % len(markers)], ls="-" if fam in ("Monte Carlo", "Mitsuba volpath") else "none",
                label=fam, ms=7, alpha=0.85)
        if fam == "orders":
            for r, xx, yy in zip(rr, x, y, strict=True):
                ax.annotate(r["label"].split(" (")[0], (xx, yy), fontsize=7, xytext=(3, 3), textcoords="offset points")
    floor = max(float(r["mc_floor"]) for r in rows)
    ax.axhline(floor, color="grey", ls=":", lw=1, label=f"MC reference noise ({floor:.3f})")
    ax.axhline(0.05, color="red", ls="--", lw=1, label="5 % target")
    ax.set_xscale("log")
    ax.set_yscale("log")
    blk, img = rows[-1].get("block", "4"), rows[-1].get("image", "32x32")
    ax.set_xlabel(f"wall time (s, 1 CPU thread, {img} px)")
    ax.set_ylabel(f"relative RMSE vs MC ({blk}x{blk}-pixel blocks, alpha>0.5)")
    ax.set_title("Cumulus 96^3: multiple-scattering methods, error vs time")
    ax.legend(fontsize=7, loc="best")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(PNG)
    print(PNG, os.path.getsize(PNG))


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("stage", choices=["mc", "render", "timing", "fov", "plot"])
    p.add_argument("--W", type=int, default=32)
    p.add_argument("--batches", type=int, default=12)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--seed0", type=int, default=1000)
    p.add_argument("--out", default="/tmp/ms_mc.pt")
    p.add_argument("--mc", default="/tmp/ms_mc.pt")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: reproducible timings on a shared machine)")
    p.add_argument("--families", default="", help="comma-separated family prefixes to run (default all)")
    p.add_argument("--csv", default=CSV)
    p.add_argument("--skip", default="", help="comma-separated config labels to leave out")
    p.add_argument("--images", default="", help="also save the rendered images and the MC mean to this .pt file")
    p.add_argument("--block", type=int, default=4, help="block size (pixels) of the main metric (rel_rmse)")
    a = p.parse_args()
    ARGS = a
    BLOCK = a.block
    {"mc": stage_mc, "render": stage_render, "timing": stage_timing, "fov": stage_fov, "plot": stage_plot}[a.stage](a)
