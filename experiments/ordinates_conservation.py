"""Does the discrete-ordinates sweep conserve energy? And would a conservative sweep be closer to
Mitsuba?

``balance``: a cloud at albedo 1 under the sun alone, its orders >= 2 solved on the
multiple-scattering grid (forward/ordinates_balance.py): exact transport sends out all the power the
(delta-M scaled) beam deposits; the ratio outgoing / deposited measures what the discrete sweep
creates (> 1) or loses (< 1). Clouds: the ten acceptance
clouds (experiments/acceptance_targets.py, rebuilt from their seeds: no Mitsuba needed), their
extinction also scaled by 0.05 (thin clouds), on the default grid (ms_downsample 2) and one 2x coarser
(ms_downsample 4), n = 4, GMRES tolerance 1e-8.

``mitsuba``: the six three-view Mitsuba targets of experiments/fit_multiview_g.py (out/multiview_g,
needs them), their true cloud rendered with each sweep at ms_downsample 2, 1 and on the density
refined 2x with ms_downsample 1, scored as in experiments/multiview_model_error.py (cloud-pixel bias
and relative RMSE on 4x4 blocks per view, the targets' own noise floor).

Sweeps compared (the first is forward/sweep.py's; the others exist only here, as measurements):

    linear_source   the default: a cell centre's radiance from its characteristic's foot on the
                    upwind plane, the source linear in optical depth between the foot and the
                    centre, the trapezoidal optical depth; the moments are the centres' radiances
    track_moments   the same transport, but the moments are track-length averages over each cell
                    (the radiance removed along the characteristics, attributed to the cells by their
                    share of the extinction): the finite-volume cell average
    conservative    the same track-length moments, and along each characteristic the source constant
                    in each half cell (the upwind cells' source weighted by their extinction): the
                    power a cell emits is sigma S V in every direction, so at albedo 1 every photon
                    removed is re-emitted and the sweep conserves energy exactly

    python experiments/ordinates_conservation.py balance [seeds] [extinction factors] [ms_downsamples]
        # -> docs/data/ordinates_conservation.csv (default: seeds 0-9, factors 1 and 0.05, grids 4 and 2)
    python experiments/ordinates_conservation.py mitsuba [seeds] [variants] [schemes]
        # -> docs/data/ordinates_conservation_mitsuba.csv (rows merged; a rerun skips those measured)
    python experiments/ordinates_conservation.py summary   # the tables of docs/multiple-scattering.md

One torch thread per process.
"""

from __future__ import annotations

import contextlib
import csv
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from forward.sweep import _interp, _interp_transpose, direction_groups, relative_attenuation  # noqa: E402

BALANCE_CSV = ROOT / "docs" / "data" / "ordinates_conservation.csv"
MITSUBA_CSV = ROOT / "docs" / "data" / "ordinates_conservation_mitsuba.csv"
SCHEMES = ("linear_source", "track_moments", "conservative")


# ---------------------------------------------------------------------------------------------
# the two alternative sweeps (same interface as forward.sweep.SweepGeometry / sweep)


class TrackGeometry:
    """Per direction group the characteristics in travel order with one virtual step past the last
    plane (its upwind half covers the last cells' downwind halves): extinction at the foot sig_up
    (bilinear, positive), the half-cell and whole-segment attenuation factors."""

    def __init__(self, sigma, spacing, dirs, interpolation="quadratic"):
        self.shape = tuple(sigma.shape)
        self.groups = []
        for grp in direction_groups(spacing, dirs.to(sigma.dtype), interpolation):
            idx, sign, L, W, W_lin = grp.idx, grp.sign, grp.length, grp.W, grp.W_lin
            sig = sigma.permute(*grp.perm)
            sig = sig.flip(0) if sign < 0 else sig
            Kg = idx.numel()
            up = _interp(sig[:, None].expand(-1, Kg, -1, -1), W_lin, None)  # foot of step j + 1, (n, Kg, b, c)
            s_u = torch.cat([torch.zeros_like(up[:1]), up], 0)  # steps 0..n
            s_i = torch.cat([sig[:, None], torch.zeros_like(sig[:1, None])], 0).expand_as(s_u)
            Lh = 0.5 * L[None, :, None, None]
            tau = Lh * (s_u + s_i)
            e = torch.exp(-tau)
            p1 = relative_attenuation(tau)
            small = tau < 1e-4
            safe = torch.where(small, torch.ones_like(tau), tau)
            a_over = torch.where(small, 0.5 - tau / 6.0, (1.0 - p1) / safe)  # A / tau
            b_over = torch.where(small, 0.5 - tau / 3.0, (p1 - e) / safe)  # B / tau
            self.groups.append(dict(idx=idx, perm=grp.perm, sign=sign, W=W, W_lin=W_lin, sig=sig, L=L,
                                    s_u=s_u, s_i=s_i, e=e, A=1.0 - p1, B=p1 - e, p1=p1, a_over=a_over,
                                    b_over=b_over, e_u=torch.exp(-Lh * s_u), p_u=relative_attenuation(Lh * s_u),
                                    e_d=torch.exp(-Lh * s_i), p_d=relative_attenuation(Lh * s_i)))


def track_sweep(geometry, Y, weights, source_coeff, beam, beam_phase, boundary, scheme="conservative"):
    """Moments (C, M, nx, ny, nz) of the track-length cell-average radiance (``scheme``:
    "track_moments" or "conservative", see the module docstring)."""
    parts = []
    for gr in geometry.groups:
        idx, perm, sign = gr["idx"], gr["perm"], gr["sign"]
        Yg, wYg = Y[idx], weights[idx, None] * Y[idx]

        def travel(x, perm=perm, sign=sign):
            lead = x.dim() - 3
            x = x.permute(*range(lead), *[lead + p for p in perm])
            return x.flip(lead) if sign < 0 else x

        S_all = torch.einsum("km,cmnab->cknab", Yg, travel(source_coeff)) if source_coeff is not None else None
        if beam is not None:
            bt = travel(beam)[:, None] * beam_phase[idx][None, :, None, None, None]
            S_all = bt if S_all is None else S_all + bt
        C = (S_all if S_all is not None else boundary).shape[0]
        n = geometry.shape[perm[0]]
        bc = boundary[:, idx] if boundary is not None else None
        zeros = Y.new_zeros((C, idx.numel()) + tuple(geometry.shape[p] for p in perm[1:]))
        Lh = 0.5 * gr["L"][None, :, None, None]
        tracks: list[torch.Tensor] = []
        I_prev = S_prev = None
        for j in range(n + 1):
            S_j = S_all[:, :, j] if (S_all is not None and j < n) else zeros
            if j == 0:
                I_up = bc[:, :, None, None].expand_as(zeros) if bc is not None else zeros
                S_up = zeros
            else:
                I_up = _interp(I_prev, gr["W"], bc)
                if scheme == "conservative":  # the upwind cells' source weighted by their extinction
                    s_up = gr["s_u"][j][None]
                    ok = s_up > 1e-12
                    weighted = _interp(gr["sig"][j - 1][None, None] * S_prev, gr["W_lin"], None)
                    S_up = torch.where(ok, weighted / torch.where(ok, s_up, torch.ones_like(s_up)),
                                       _interp(S_prev, gr["W_lin"], None))
                else:
                    S_up = _interp(S_prev, gr["W"], None)
            if scheme == "conservative":  # constant source in each half: removed = I_start - I_end + S tau
                e_u, p_u, e_d, p_d = (gr[k][j][None] for k in ("e_u", "p_u", "e_d", "p_d"))
                I_mid = I_up * e_u + S_up * (1.0 - e_u)
                q_up = Lh * ((I_up - S_up) * p_u + S_up)  # removed / sigma in the upwind half
                I_j = I_mid * e_d + S_j * (1.0 - e_d)
                q_own = Lh * ((I_mid - S_j) * p_d + S_j)
            else:  # the default's linear source, removed = I_up - I_j + tau (S_up + S_j) / 2 shared by sigma
                e, A, B, p1, ao, bo = (gr[k][j][None] for k in ("e", "A", "B", "p1", "a_over", "b_over"))
                I_j = I_up * e + S_j * A + S_up * B
                q_up = q_own = Lh * (I_up * p1 - S_j * ao - S_up * bo + 0.5 * (S_up + S_j))
            if j > 0:
                tracks[-1] = tracks[-1] + _interp_transpose(q_up, gr["W_lin"])
            if j < n:
                tracks.append(q_own)
                I_prev, S_prev = I_j, S_j
        mean = torch.stack(tracks, 2) / (2 * Lh[:, :, None])  # (C, Kg, n, b, c) track-length averages
        mean = mean.flip(2) if sign < 0 else mean
        moments = torch.einsum("km,cknab->cmnab", wYg, mean)
        parts.append(moments.permute(0, 1, *[2 + perm.index(q) for q in range(3)]))
    return sum(parts)


@contextlib.contextmanager
def sweep_scheme(scheme: str):
    """Inside this block forward.ordinates solves with ``scheme`` (its transposes by autograd)."""
    import forward.ordinates as o

    if scheme == "linear_source":
        yield
        return
    saved = o.SweepGeometry, o.sweep, o.implicit_linear_solve
    solve = o.implicit_linear_solve
    o.SweepGeometry = TrackGeometry
    o.sweep = lambda *a: track_sweep(*a, scheme=scheme)
    o.implicit_linear_solve = lambda T, b, params, transpose=None, **kw: solve(T, b, params, transpose=None, **kw)
    try:
        yield
    finally:
        o.SweepGeometry, o.sweep, o.implicit_linear_solve = saved


# ---------------------------------------------------------------------------------------------
# balance


def energy_balance(extinction, spec, medium, sun_direction, ds: int, scheme: str, n: int = 4) -> dict:
    """forward.ordinates_balance.energy_balance of a cloud on its multiple-scattering grid (ms_downsample
    ``ds``) with ``scheme``'s sweep, plus the median scaled optical depth of its cloud cells."""
    from forward.orders import _scaled_sun_beam, downsample
    from forward.ordinates import delta_m_scaling
    from forward.ordinates_balance import energy_balance as balance_of
    from forward.transmittance import optical_depth_towards

    ext = extinction.to(torch.float64)
    tau = optical_depth_towards(ext, spec, sun_direction.to(torch.float64))
    sig_c, cspec = downsample(ext, spec, ds)

    class Settings:
        ordinates_n = n
        ms_downsample = ds

    beam = _scaled_sun_beam(ext, tau, spec, medium, Settings)
    t0 = time.perf_counter()
    with sweep_scheme(scheme):
        r = balance_of(sig_c, cspec.spacing, medium, beam, sun_direction, n=n)
    cell_tau = delta_m_scaling(medium, 1.0, n).factor * sig_c * max(cspec.spacing)
    cloud = cell_tau[cell_tau > 0.01 * cell_tau.max()]
    return dict(r, median_cloud_cell_scaled_tau=float(cloud.median()), seconds=time.perf_counter() - t0)


def balance(seeds: list[int], factors: list[float], grids: list[int]) -> None:
    import dataclasses

    from acceptance_targets import acceptance_scene

    from cloudfit.scene import build_scene, parse_scene

    rows = []
    for seed in seeds:
        sd, truth = acceptance_scene(seed)
        st = build_scene(parse_scene(sd), dtype=torch.float64)
        medium = dataclasses.replace(st.medium, albedo=torch.tensor(1.0, dtype=torch.float64))
        for factor in factors:
            ext = medium.extinction_scale * factor * st.density.values.to(torch.float64)
            for ds in grids:
                for scheme in SCHEMES:
                    r = energy_balance(ext, st.density.spec, medium, st.sun.direction, ds, scheme)
                    rows.append(dict(seed=seed, tau_view=truth["optical_thickness"] * factor, g=truth["g"],
                                     phase=truth["phase"], extinction_factor=factor, ms_downsample=ds, scheme=scheme, **r))
                    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()}, flush=True)
                    _merge(BALANCE_CSV, rows[-1], ("seed", "extinction_factor", "ms_downsample", "scheme"))


# ---------------------------------------------------------------------------------------------
# against Mitsuba


VARIANTS = {"ds2": dict(ms_downsample=2), "ds1": dict(ms_downsample=1), "fine_ds1": dict(refine=2, ms_downsample=1)}


def mitsuba(seeds: list[int], variants: list[str], schemes: list[str]) -> None:
    import multiview_model_error as mme

    for seed in seeds:
        target = mme.Seed(seed)
        for scheme in schemes:
            for name in variants:
                key = (str(seed), scheme, name)
                if any((r["seed"], r["scheme"], r["variant"]) == key for r in _read(MITSUBA_CSV)):
                    continue  # measured already (a rerun resumes)
                mme.VARIANTS[f"{scheme}_{name}"] = dict(ordinates_interpolation="quadratic", **VARIANTS[name])
                with sweep_scheme(scheme):
                    r = mme.errors(target, f"{scheme}_{name}")
                r = dict(r, scheme=scheme, variant=name)
                print(seed, scheme, name, f"loss {r['loss']:.4f}",
                      " ".join(f"{v}: {r[v + '_bias']:+.3f} / {r[v + '_rmse_4x4']:.3f} (floor {r[v + '_floor_4x4']:.3f})"
                               for v in mme.VIEW_NAMES), f"{r['seconds']:.0f} s", flush=True)
                _merge(MITSUBA_CSV, r, ("seed", "scheme", "variant"))


def summary() -> None:
    """The tables of docs/multiple-scattering.md ("Energy balance of the sweep") from the CSVs."""
    import statistics

    rows = _read(BALANCE_CSV)
    print("| scheme | extinction | ms_downsample | median cloud cell tau' | outgoing / deposited: median (min - max) |")
    print("|---|---|---|---|---|")
    for scheme in SCHEMES:
        for factor in sorted({r["extinction_factor"] for r in rows}, key=float, reverse=True):
            for ds in sorted({r["ms_downsample"] for r in rows}, key=int, reverse=True):
                sel = [r for r in rows if (r["scheme"], r["extinction_factor"], r["ms_downsample"]) == (scheme, factor, ds)]
                if sel:
                    ratio = [float(r["ratio"]) for r in sel]
                    cell = statistics.median(float(r["median_cloud_cell_scaled_tau"]) for r in sel)
                    print(f"| {scheme} | x {float(factor):g} | {ds} | {cell:.2f} | {statistics.median(ratio):.3f} "
                          f"({min(ratio):.3f} - {max(ratio):.3f}) |")
    views = ("front", "side", "towards_sun")
    rows = _read(MITSUBA_CSV)
    seeds = sorted({r["seed"] for r in rows}, key=int)
    print()
    print("| scheme, grid | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |")
    print("|---|" + "---|" * (len(seeds) + 1))
    floors = {r["seed"]: statistics.mean(float(r[f"{v}_floor_4x4"]) for v in views) for r in rows}
    print("| Mitsuba's own noise floor | " + " | ".join(f"{100 * floors[s]:.1f}" for s in seeds)
          + f" | {100 * statistics.mean(floors.values()):.1f} |")
    for scheme in SCHEMES:
        for name in VARIANTS:
            cells, values = [], []
            for s in seeds:
                r = [x for x in rows if (x["seed"], x["scheme"], x["variant"]) == (s, scheme, name)]
                if r:
                    v = statistics.mean(float(r[0][f"{w}_rmse_4x4"]) for w in views)
                    bias = float(r[0]["front_bias"])
                    cells.append(f"{100 * v:.1f} ({100 * bias:+.0f})")
                    values.append(v)
                else:
                    cells.append("")
            if values:
                mean = f"{100 * statistics.mean(values):.1f}" if len(values) == len(seeds) else ""
                print(f"| {scheme}, {name} | " + " | ".join(cells) + f" | {mean} |")


def _read(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _merge(path: Path, row: dict, keys: tuple) -> None:
    """Add ``row`` to the CSV at ``path`` (replacing a row with the same ``keys``), under a lock so
    that two processes measuring different seeds can share the file."""
    import fcntl

    lock_path = ROOT / "out" / f"{path.stem}.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        rows = [r for r in _read(path) if tuple(str(r[k]) for k in keys) != tuple(str(row[k]) for k in keys)]
        _write(path, rows + [row])


def _write(path: Path, rows: list[dict]) -> None:
    from cloudfit.fsutil import atomic_path

    fields = list(dict.fromkeys(k for r in rows for k in r))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)


def main() -> None:
    torch.set_num_threads(1)
    cmd = sys.argv[1] if len(sys.argv) > 1 else "balance"
    if cmd == "balance":
        seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 else list(range(10))
        factors = [float(s) for s in sys.argv[3].split(",")] if len(sys.argv) > 3 else [1.0, 0.05]
        grids = [int(s) for s in sys.argv[4].split(",")] if len(sys.argv) > 4 else [4, 2]
        balance(seeds, factors, grids)
    elif cmd == "mitsuba":
        seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 else [1, 3, 5, 6, 7, 8]
        variants = sys.argv[3].split(",") if len(sys.argv) > 3 else list(VARIANTS)
        schemes = sys.argv[4].split(",") if len(sys.argv) > 4 else list(SCHEMES)
        mitsuba(seeds, variants, schemes)
    elif cmd == "summary":
        summary()
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main()
