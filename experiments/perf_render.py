"""Time and peak memory of forward and forward+backward renders (docs/performance.md).

Each configuration runs in its own subprocess so that peak RSS (resource.ru_maxrss) belongs to it.
Usage: python experiments/perf_render.py [--methods none,auto] [--out docs/data/perf_render.csv]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import subprocess
import sys

CHILD = r'''
import json, resource, sys, time, torch
from cloudfit.presets import preset
from cloudfit.scene import build_scene, parse_scene
from forward.grid import DensityGrid
from forward.metaballs import voxelize_metaballs
from forward.render import render
res, px, method, backward, device = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1", sys.argv[5]
torch.set_num_threads(int(sys.argv[6]))
d = preset("cumulus")
d["density"]["resolution"] = res
d["camera"]["width"] = d["camera"]["height"] = px
d["render"]["multiple_scattering"] = method
st = build_scene(parse_scene(d), device=device)
hull = st.ray_hull()
c, r, dens = st.metaballs
c = c.clone().requires_grad_(backward)
ext = st.medium.extinction_scale.clone().requires_grad_(backward)
st.medium.extinction_scale = ext
def run():
    grid = DensityGrid(voxelize_metaballs(c, r, dens, st.density.spec), st.density.spec)
    out = render(grid, st.medium, st.sun, st.sky, st.camera, st.settings, hull)
    if backward:
        out.radiance.sum().backward()
    if device == "cuda":
        torch.cuda.synchronize()
    return out
run()  # warm-up
times = []
for _ in range(3):
    t = time.perf_counter(); out = run(); times.append(time.perf_counter() - t)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
if device == "cuda":
    peak = torch.cuda.max_memory_allocated() / 2**20
print(json.dumps(dict(seconds=sorted(times)[1], peak_mib=peak, voxels=st.density.spec.num_voxels, info=out.info)))
'''


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--methods", default="none,auto")
    ap.add_argument("--grids", default="64,96,128")
    ap.add_argument("--images", default="128,256")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="docs/data/perf_render.csv")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per run")
    args = ap.parse_args()
    rows = []
    for method in args.methods.split(","):
        for res in map(int, args.grids.split(",")):
            for px in map(int, args.images.split(",")):
                row = dict(method=method, grid=res, image=px)
                for backward in (0, 1):
                    cmd = [sys.executable, "-c", CHILD, str(res), str(px), method, str(backward), args.device, str(args.threads)]
                    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
                    data = json.loads(proc.stdout.strip().splitlines()[-1])
                    key = "fwd_bwd" if backward else "fwd"
                    row[f"{key}_s"] = round(data["seconds"], 3)
                    row[f"{key}_peak_mib"] = round(data["peak_mib"], 1)
                    row["voxels"] = data["voxels"]
                print(row, flush=True)
                rows.append(row)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    # scaling exponents (log-log slope) in voxels at fixed image and in pixels at fixed grid
    for method in args.methods.split(","):
        sub = [r for r in rows if r["method"] == method]
        for key in ("fwd_s", "fwd_bwd_s"):
            px0 = min(r["image"] for r in sub)
            a = [r for r in sub if r["image"] == px0]
            if len(a) > 1:
                k = (math.log(a[-1][key]) - math.log(a[0][key])) / (math.log(a[-1]["voxels"]) - math.log(a[0]["voxels"]))
                print(f"{method} {key}: exponent in voxels at {px0}^2 = {k:.2f}")
            g0 = 96
            b = sorted([r for r in sub if r["grid"] == g0], key=lambda r: r["image"])
            if len(b) > 1:
                k = (math.log(b[-1][key]) - math.log(b[0][key])) / (2 * math.log(b[-1]["image"] / b[0]["image"]))
                print(f"{method} {key}: exponent in pixels at {g0}^3 = {k:.2f}")
    print("machine:", platform.processor() or platform.machine(), os.cpu_count(), "cores;", args.threads, "torch threads")


if __name__ == "__main__":
    main()
