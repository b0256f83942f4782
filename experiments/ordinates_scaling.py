"""How the discrete-ordinates render's time and memory grow with voxels, pixels and angular
resolution: the cumulus preset voxelised at 64^3 .. 192^3 (longest axis), ms_downsample 2, sun only,
n = 2 / 4 (and 6 at 96^3 and 192^3), 128^2 px (and 256^2 at 96^3). Each configuration runs in its own process so that its
peak resident memory (ru_maxrss) is its own; one torch thread.

    python experiments/ordinates_scaling.py            # -> docs/data/ordinates_scaling.csv
    python experiments/ordinates_scaling.py one RES N PX   # one configuration (used by the above)
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "docs" / "data" / "ordinates_scaling.csv"
CONFIGS = [(r, n, 128) for r in (64, 96, 128, 192) for n in (2, 4)] + [(96, 6, 128), (192, 6, 128), (96, 4, 256)]


def one(res: int, n: int, px: int) -> dict:
    import torch

    torch.set_num_threads(1)
    from cloudfit.presets import preset
    from cloudfit.scene import build_scene, parse_scene
    from forward.lights import ConstantSky
    from forward.render import render

    cfg = preset("cumulus")
    cfg["density"]["resolution"] = res
    cfg["camera"].update(width=px, height=px)
    sc = build_scene(parse_scene(cfg))
    sky = ConstantSky(torch.zeros(3, dtype=sc.density.values.dtype))
    st = dataclasses.replace(sc.settings, multiple_scattering="discrete_ordinates", ordinates_n=n, sky_elements=0)
    t = time.perf_counter()
    out = render(sc.density, sc.medium, sc.sun, sky, sc.camera, st, sc.ray_hull())
    dt = time.perf_counter() - t
    o = out.info.get("ordinates", {})
    return dict(resolution=res, grid="x".join(map(str, sc.density.spec.shape)), ms_grid="x".join(map(str, out.info["ms_grid"])),
                n=n, directions=2 * n * n, pixels=px * px, forward_s=round(dt, 2),
                ms_s=round(out.timings.get("multiple_scattering", float("nan")), 2),
                gmres_iterations=o.get("iterations"),
                peak_rss_mib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0))


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "one":
        print(json.dumps(one(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))))
        return
    rows = []
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for res, n, px in CONFIGS:
        r = subprocess.run([sys.executable, __file__, "one", str(res), str(n), str(px)], capture_output=True, text=True,
                           env=env, check=True)
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
