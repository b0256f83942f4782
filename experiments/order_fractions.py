"""Fractions of the light leaving a homogeneous cloud slab by scattering order, from the exact slab
Monte Carlo (``forward.montecarlo.slab_radiance``).

For tau in {0.5, 1, 2, 5, 10, 20, 50, 100}, Henyey-Greenstein and Cornette-Shanks phase functions
with g = 0.85 (pure lobes, no Rayleigh part), single-scattering albedo 0.99 and 0.9999 and the sun
at 0 and 60 degrees zenith, it reports, for several directions of the reflected and transmitted
radiance (including near-forward transmission 5 degrees from the beam and exact back-scatter) and
for the hemispherical reflectance / diffuse transmittance, the fraction carried by orders 1, 2, 3
and >= 4, plus two other readings of the paper's percentages: orders 2 and 3 as fractions of the
sum of orders 1-3 (the paper truncates after order 3) and as ratios to order 1.

It then checks two claims:
  A. "at tau >= 5 orders 4+ carry more than half the light";
  B. Nishita et al. 1996, section 3.4: "the percentages of the 2nd and 3rd order of scattering are
     roughly 10-40 % and 1-3 % for small phase angles (less than 10 deg), 40-70 % and 2-10 % for
     large phase angles".

Writes docs/data/order_fractions.csv and docs/data/order_fractions.md. Run from the repository root:

    OMP_NUM_THREADS=1 python experiments/order_fractions.py [--photons 40000] [--quick]

Runtime about 3-4 minutes on one core with the defaults (80000 photons per case).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from forward.montecarlo import slab_radiance  # noqa: E402

TAUS = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
MODELS = (("HG", "henyey_greenstein"), ("CS", "cornette_shanks"))
ALBEDOS = (0.99, 0.9999)
SUN_ZENITHS = (0.0, 60.0)
G = 0.85
MAX_ORDER = 4  # orders 0..3 separately, index 4 = orders >= 4


def views(sun_zenith_deg: float):
    """(name, mu, phi) propagation directions (mu > 0 reflected, < 0 transmitted; phi relative to the
    beam's propagation azimuth, radians)."""
    th0 = math.radians(sun_zenith_deg)
    return [
        ("R_nadir", 1.0, 0.0),  # seen from straight above
        ("R_backscatter", math.cos(th0), math.pi),  # towards the sun (scattering angle 180 deg)
        ("R_mu0.5_phi0", 0.5, 0.0),  # reflected on the side away from the sun
        ("R_mu0.5_phi90", 0.5, math.pi / 2),
        ("T_forward5", -math.cos(th0 + math.radians(5.0)), 0.0),  # 5 deg from the beam
        ("T_zenith", -1.0, 0.0),  # seen from straight below
        ("T_mu0.5_phi180", -0.5, math.pi),
    ]


def scattering_angle_deg(mu0: float, mu: float, phi: float) -> float:
    s0, sv = math.sqrt(max(0.0, 1 - mu0 * mu0)), math.sqrt(max(0.0, 1 - mu * mu))
    c = s0 * sv * math.cos(phi) - mu0 * mu
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def fractions(per_order, per_order_err, total, total_err):
    """Fractions of orders 1, 2, 3, >=4 of ``total`` and conservative 1-sigma errors
    (|d(a/b)| <= (da + (a/b) db) / b, ignoring the positive correlation that makes it smaller)."""
    out, err = [], []
    for k in (1, 2, 3, 4):
        f = per_order[k] / total
        out.append(f)
        err.append((per_order_err[k] + abs(f) * total_err) / total)
    s123 = per_order[1] + per_order[2] + per_order[3]
    out += [per_order[2] / s123, per_order[3] / s123]
    out += [per_order[2] / per_order[1], per_order[3] / per_order[1]]
    return out, err


def run(photons: int, taus, seed: int = 2024):
    rows = []
    t_start = time.time()
    case = 0
    for tau in taus:
        for mname, model in MODELS:
            for albedo in ALBEDOS:
                for zen in SUN_ZENITHS:
                    mu0 = math.cos(math.radians(zen))
                    vs = views(zen)
                    case += 1
                    t0 = time.time()
                    r = slab_radiance(tau, albedo, G, model, mu0, [v[1] for v in vs], [v[2] for v in vs],
                                      n_photons=photons, seed=seed + case, max_order=MAX_ORDER)
                    dt = time.time() - t0
                    po, pe = r["radiance_per_order"], r["radiance_per_order_stderr"]
                    base = dict(tau=tau, phase=mname, albedo=albedo, sun_zenith_deg=zen, n_photons=photons,
                                seed=seed + case)
                    for i, (name, mu, phi) in enumerate(vs):
                        f, e = fractions(po[:, i].tolist(), pe[:, i].tolist(), float(r["radiance"][i]),
                                         float(r["radiance_stderr"][i]))
                        rows.append(dict(base, quantity=name, mu=mu, phi_deg=math.degrees(phi),
                                         scattering_angle_deg=scattering_angle_deg(mu0, mu, phi),
                                         total=float(r["radiance"][i]), total_stderr=float(r["radiance_stderr"][i]),
                                         f1=f[0], f2=f[1], f3=f[2], f4plus=f[3], f1_err=e[0], f2_err=e[1],
                                         f3_err=e[2], f4plus_err=e[3], f2_of_123=f[4], f3_of_123=f[5],
                                         r2_over_1=f[6], r3_over_1=f[7]))
                    for name, key, err_key, tot_key in (
                            ("R_hemispherical", "reflectance_per_order", "reflectance_per_order_stderr", "reflectance"),
                            ("T_hemispherical_diffuse", "transmittance_per_order", "transmittance_per_order_stderr",
                             "transmittance")):
                        po_h, pe_h = r[key].tolist(), r[err_key].tolist()
                        tot, tot_e = float(r[tot_key]), float(r[tot_key + "_stderr"])
                        f, e = fractions(po_h, pe_h, tot, tot_e)
                        rows.append(dict(base, quantity=name, mu=float("nan"), phi_deg=float("nan"),
                                         scattering_angle_deg=float("nan"), total=tot, total_stderr=tot_e,
                                         f1=f[0], f2=f[1], f3=f[2], f4plus=f[3], f1_err=e[0], f2_err=e[1],
                                         f3_err=e[2], f4plus_err=e[3], f2_of_123=f[4], f3_of_123=f[5],
                                         r2_over_1=f[6], r3_over_1=f[7]))
                    print(f"tau={tau:6.1f} {mname} albedo={albedo} sun_zenith={zen:4.0f}: R={float(r['reflectance']):.4f} "
                          f"T_diffuse={float(r['transmittance']):.4f} ({dt:.1f} s)", flush=True)
    print(f"total {time.time() - t_start:.0f} s")
    return rows


FIELDS = ["tau", "phase", "albedo", "sun_zenith_deg", "quantity", "mu", "phi_deg", "scattering_angle_deg",
          "total", "total_stderr", "f1", "f2", "f3", "f4plus", "f1_err", "f2_err", "f3_err", "f4plus_err",
          "f2_of_123", "f3_of_123", "r2_over_1", "r3_over_1", "n_photons", "seed"]


def write_csv(rows, path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def pct(x):
    return f"{100 * x:.1f}"


def claims(rows):
    lines = []
    thick = [r for r in rows if r["tau"] >= 5.0]
    below = [r for r in thick if r["f4plus"] <= 0.5]
    worst = min(thick, key=lambda r: r["f4plus"])
    lines.append("Claim A (tau >= 5: orders >= 4 carry more than half the light): "
                 + ("HOLDS" if not below else f"FAILS in {len(below)} of {len(thick)} rows")
                 + f"; smallest f4+ at tau >= 5 is {pct(worst['f4plus'])} % ({worst['quantity']}, tau {worst['tau']}, "
                 f"{worst['phase']}, albedo {worst['albedo']}, sun zenith {worst['sun_zenith_deg']:.0f}).")
    for tau in sorted({r["tau"] for r in rows}):
        sel = [r for r in rows if r["tau"] == tau]
        lo, hi = min(r["f4plus"] for r in sel), max(r["f4plus"] for r in sel)
        lines.append(f"  tau {tau:g}: f4+ ranges {pct(lo)} - {pct(hi)} % over all directions / cases")
    for tau in sorted({r["tau"] for r in rows}):
        sel = [r for r in rows if r["tau"] == tau and r["quantity"] == "T_forward5"]
        if sel:
            f2 = [r["f2"] for r in sel]
            f3 = [r["f3"] for r in sel]
            g2 = [r["f2_of_123"] for r in sel]
            g3 = [r["f3_of_123"] for r in sel]
            lines.append(f"Claim B, 5 deg forward transmission, tau {tau:g}: order 2 {pct(min(f2))}-{pct(max(f2))} %, "
                         f"order 3 {pct(min(f3))}-{pct(max(f3))} % of all orders; of orders 1-3: "
                         f"{pct(min(g2))}-{pct(max(g2))} % and {pct(min(g3))}-{pct(max(g3))} %; ratio to order 1: "
                         f"{pct(min(r['r2_over_1'] for r in sel))}-{pct(max(r['r2_over_1'] for r in sel))} % and "
                         f"{pct(min(r['r3_over_1'] for r in sel))}-{pct(max(r['r3_over_1'] for r in sel))} % "
                         "(paper: 10-40 %, 1-3 %)")
    for tau in sorted({r["tau"] for r in rows}):
        sel = [r for r in rows if r["tau"] == tau and r["quantity"] in ("R_backscatter", "R_nadir")]
        if sel:
            g2 = [r["f2_of_123"] for r in sel]
            g3 = [r["f3_of_123"] for r in sel]
            f2 = [r["f2"] for r in sel]
            f3 = [r["f3"] for r in sel]
            lines.append(f"Claim B, reflection (large phase angles 120-180 deg), tau {tau:g}: "
                         f"order 2 {pct(min(f2))}-{pct(max(f2))} %, "
                         f"order 3 {pct(min(f3))}-{pct(max(f3))} % of all; of orders 1-3: {pct(min(g2))}-{pct(max(g2))} % and "
                         f"{pct(min(g3))}-{pct(max(g3))} %; ratio to order 1: "
                         f"{pct(min(r['r2_over_1'] for r in sel))}-{pct(max(r['r2_over_1'] for r in sel))} % and "
                         f"{pct(min(r['r3_over_1'] for r in sel))}-{pct(max(r['r3_over_1'] for r in sel))} % "
                         "(paper: 40-70 %, 2-10 %)")
    return lines


def write_markdown(rows, path: Path, claim_lines):
    out = ["# Scattering-order fractions of the light leaving a homogeneous slab", "",
           "Generated by `experiments/order_fractions.py` with `forward.montecarlo.slab_radiance` "
           f"({rows[0]['n_photons']} photons per case, g = {G}, no Rayleigh part, no ground). "
           "Directions are propagation directions: R_* leave the top (reflection), T_* the bottom "
           "(transmission, diffuse only); `angle` is the scattering angle between the beam and the "
           "direction. f_n = fraction of the radiance (or hemispherical flux) carried by order n, "
           "f4+ by orders >= 4, in percent; `2/(1-3)` and `3/(1-3)` are orders 2 and 3 as fractions of "
           "the sum of orders 1-3, `2/1` and `3/1` their ratios to order 1 (both meaningless where orders 1-3 "
           "carry almost nothing, e.g. forward transmission at tau >= 20). "
           "Monte Carlo 1-sigma errors of the fractions are in the CSV.", "",
           "## Claims", ""]
    out += [f"- {c.strip()}" for c in claim_lines]
    groups = sorted({(r["phase"], r["albedo"], r["sun_zenith_deg"]) for r in rows})
    for ph, al, zen in groups:
        out += ["", f"## {ph}, albedo {al}, sun zenith {zen:.0f} deg", "",
                "| tau | quantity | angle | total | f1 | f2 | f3 | f4+ | 2/(1-3) | 3/(1-3) | 2/1 | 3/1 |",
                "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            if (r["phase"], r["albedo"], r["sun_zenith_deg"]) != (ph, al, zen):
                continue
            ang = "" if math.isnan(r["scattering_angle_deg"]) else f"{r['scattering_angle_deg']:.0f}"
            out.append(f"| {r['tau']:g} | {r['quantity']} | {ang} | {r['total']:.4g} | {pct(r['f1'])} | {pct(r['f2'])} | "
                       f"{pct(r['f3'])} | {pct(r['f4plus'])} | {pct(r['f2_of_123'])} | {pct(r['f3_of_123'])} | "
                       f"{pct(r['r2_over_1'])} | {pct(r['r3_over_1'])} |")
    path.write_text("\n".join(out) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photons", type=int, default=80_000)
    ap.add_argument("--quick", action="store_true", help="tau <= 10 and 10000 photons (a smoke run)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "data")
    args = ap.parse_args()
    taus = tuple(t for t in TAUS if t <= 10) if args.quick else TAUS
    photons = 10_000 if args.quick else args.photons
    rows = run(photons, taus)
    write_csv(rows, args.out / "order_fractions.csv")
    lines = claims(rows)
    write_markdown(rows, args.out / "order_fractions.md", lines)
    print()
    for line in lines:
        print(line)
    # a compact table on stdout: forward transmission and nadir reflection
    print("\n| tau | phase | albedo | sun zen | view | angle | f1 | f2 | f3 | f4+ |")
    print("|---:|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["quantity"] in ("T_forward5", "R_nadir", "R_hemispherical"):
            ang = "" if math.isnan(r["scattering_angle_deg"]) else f"{r['scattering_angle_deg']:.0f}"
            print(f"| {r['tau']:g} | {r['phase']} | {r['albedo']} | {r['sun_zenith_deg']:.0f} | {r['quantity']} | {ang} | "
                  f"{pct(r['f1'])} | {pct(r['f2'])} | {pct(r['f3'])} | {pct(r['f4plus'])} |")
    print(f"\nwrote {args.out / 'order_fractions.csv'} and {args.out / 'order_fractions.md'}")


if __name__ == "__main__":
    main()
