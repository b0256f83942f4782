"""How long a default single-view fit takes at 128^2 on this machine's 2 cores (issue target: under
5 min), and where the time goes by stage.

Targets: the acceptance set's random clouds (``experiments/acceptance_targets.acceptance_scene``,
real-cloud optics, sun in front / at the side / behind) rendered at 128x128 by cloudfit itself with
the discrete ordinates at n = 4 and the sky through the solve: a model other than the fit's (n = 2),
but not another renderer, so the fitted physics here is not an acceptance result (that is
experiments/fit_acceptance.py on Mitsuba targets); this measures time. Fits: ``FitOptions()``
defaults (time limit 900 s), torch's default threads (2 here), one fit at a time.

    python experiments/fit_time_128.py [seed ...]     -> docs/data/fit_time_128.csv
"""

from __future__ import annotations

import csv
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from acceptance_targets import acceptance_scene  # noqa: E402

from cloudfit.fit import FitOptions, fit  # noqa: E402
from cloudfit.fit.targets import render_scene_target  # noqa: E402

OUT = ROOT / "docs" / "data" / "fit_time_128.csv"
WORK = ROOT / "out" / "fit_time_128"


def one(seed: int) -> dict:
    sd, truth = acceptance_scene(seed, size=128)
    sd["render"].update(multiple_scattering="discrete_ordinates", ordinates_n=4, sky_elements=6)
    target = render_scene_target(sd, name=f"acceptance128:seed{seed}")
    t0 = time.perf_counter()
    res = fit(target, FitOptions(), outdir=WORK / f"seed{seed}", progress=False)
    wall = time.perf_counter() - t0
    rep = json.loads((WORK / f"seed{seed}" / "report.json").read_text())
    row = dict(seed=seed, geometry=truth["geometry"], sky=truth["sky"], tau_true=round(truth["optical_thickness"], 2),
               g_true=round(truth["g"], 4), threads=torch.get_num_threads(), status=res.status.value,
               wall_s=round(wall, 1), fit_s=round(res.time_s, 1), cloud_rel_rmse=round(res.metrics["cloud_rel_rmse"], 4),
               g_fit=round(float(res.state.g), 4), balls=res.state.num_balls)
    tau = rep.get("parameters", {}).get("optical_thickness", {})
    row["tau_fit"] = round(float(tau.get("value", float("nan"))), 2)
    row["tau_sigma"] = round(float(tau.get("sigma", float("nan"))), 2)
    for stage, hs in itertools.groupby(res.history, key=lambda h: h["stage"]):
        hs = list(hs)
        per = (hs[-1]["time_s"] - hs[0]["time_s"]) / max(len(hs) - 1, 1)
        row[f"stage{stage}_s_per_iter"] = round(per, 3)
        row[f"stage{stage}_iters"] = len(hs)
    row["uncertainty_and_report_s"] = round(wall - (res.history[-1]["time_s"] if res.history else 0.0), 1)
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    seeds = [int(a) for a in sys.argv[1:]] or [0, 1, 2]
    rows = [one(s) for s in seeds]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(OUT, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    walls = np.array([r["wall_s"] for r in rows])
    print(f"wall: {walls.min():.0f}-{walls.max():.0f} s over {len(rows)} fits; under 300 s: {(walls < 300).sum()}/{len(rows)}")


if __name__ == "__main__":
    main()
