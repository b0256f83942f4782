"""The paper's reference pattern for 2nd and 3rd order scattering (section 3.4), as written.

Step 1 (``build_reference_pattern``): in a sample space of (2n+1)^3 voxels of uniform extinction equal
to the cloud's mean, centred on the receiving voxel P, evaluate every 2nd-order path P1 -> P and every
3rd-order path P2 -> P1 -> P for the current sun direction, view direction, voxel size, extinction and
phase function. Each path's weight is the *modified form factor*: the geometric voxel-to-voxel form
factor integral(dV / r^2) (sub-voxel integration for the near field, where 1 / r^2 and the phase angle
vary inside the voxel) multiplied by the phase values at each scattering angle. Paths are sorted by
their contribution in the uniform space (which includes the sun's attenuation and the attenuation
between voxels) and kept until their cumulative share reaches r (default 0.8); the bounding box of
the kept voxels is the adaptive pattern size.

Step 2 (``apply_reference_pattern``): the pattern is moved over the whole grid like a 3-D filter. For
each kept path the stored modified form factor is combined with the *real* extinction at the
scattering voxels, the *real* sun transmittance there, and the *real* attenuation between the voxels
(optical depth along the segment, recomputed from the actual density at integer-rounded points, a
shift-and-add like the filter itself). Optionally only n1 of the n2 kept paths are used, drawn at
random, with the paper's correction.

Step 3 happens in the renderer: first order is exact per sample; 2nd and 3rd order are stored per
voxel and interpolated trilinearly.

Directions: ``sun_direction`` points towards the sun; ``view_direction`` is the camera ray (camera ->
scene). For light arriving along propagation direction a and leaving along b the phase argument is
a . b. Output J has radiance units per unit sun irradiance: J2(P) is the 2nd-order source function
in the view direction, to be multiplied by extinction in the ray march.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from forward.phase import phase_function


@dataclass
class ReferencePattern:
    """Kept paths of one sample space.

    offsets2 (n2, 3) integer voxel offsets P1 - P; weight2 (n2,) albedo^2 x modified form factor (km^2
    x sr^-2 / km^2 ... i.e. per unit extinction^2: J2 = sum w * sigma(P1) * T_sun(P1) * exp(-tau)).
    offsets3_first (n3, 3) P1 - P, offsets3_second (n3, 3) P2 - P1, weight3 (n3,).
    ``stats`` says how many paths there were, how many were kept and what share they carry."""

    offsets2: torch.Tensor
    weight2: torch.Tensor
    offsets3_first: torch.Tensor
    offsets3_second: torch.Tensor
    weight3: torch.Tensor
    stats: dict


def _subvoxel_points(offsets: torch.Tensor, h: torch.Tensor, near: int, dtype,
                     m_face: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """Sub-voxel sample positions (relative to P's centre, km) and volumes for every offset: m^3
    sub-voxels with m = ``m_face`` (4) for |o|_inf <= 1, 2 for |o|_inf <= near, 1 beyond. Returns
    padded (N, 64, 3) positions and (N, 64) volumes (0 for padding)."""
    inf = offsets.abs().max(1).values
    m = torch.where(inf <= 1, m_face, torch.where(inf <= near, 2, 1))
    out_p = torch.zeros(offsets.shape[0], 64, 3, dtype=dtype)
    out_v = torch.zeros(offsets.shape[0], 64, dtype=dtype)
    vol = float(h.prod())
    for mm in (1, 2, 4):
        sel = m == mm
        if not sel.any():
            continue
        f = (torch.arange(mm, dtype=dtype) + 0.5) / mm - 0.5
        sub = torch.stack(torch.meshgrid(f, f, f, indexing="ij"), -1).reshape(-1, 3)  # (mm^3, 3)
        pts = (offsets[sel].to(dtype)[:, None, :] + sub[None]) * h
        out_p[sel, : mm**3] = pts
        out_v[sel, : mm**3] = vol / mm**3
    return out_p, out_v


def _path_weights(offsets, h, g, rayleigh_fraction, phase_model, s, r, dtype):
    """Modified form factors of a sample space for given phase parameters and directions.

    Returns (w2 (N,), pair_weight(j1, j2)) without the albedo factors: w2[j] for the 2nd-order path
    from offsets[j] to P, pair_weight for the 3rd-order path with o1 = offsets[j1], o2 = offsets[j2]."""

    def p(c):
        return phase_function(c.clamp(-1.0, 1.0), g, phase_model, rayleigh_fraction)

    pts, vols = _subvoxel_points(offsets, h, 2, dtype)  # (N, S, 3)
    dist = pts.norm(dim=-1).clamp_min(1e-9)
    unit = pts / dist[..., None]  # direction P -> x
    inv_r2 = vols / dist**2
    # 2nd order: sun -> x (scatter) -> P (scatter) -> eye. At x: in -s, out -unit: cos = s . unit.
    # At P: in -unit, out -r: cos = unit . r.
    w2 = (inv_r2 * p((unit * s).sum(-1)) * p((unit * r).sum(-1))).sum(1)

    # 3rd order: sun -> P2 -> P1 -> P -> eye, o1 = P1 - P, o2 = P2 - P1. Angles: at P2 s . o2^, at P1
    # o2^ . o1^, at P o1^ . r. Away from the receiving voxel the form factors use the voxel-centre
    # directions; when o1 = 0 (P1 inside P's voxel) or o2 = 0 the direction of that hop is spread over
    # the whole sphere, so the two phase values that share it are integrated together over the
    # sub-voxels (the average of a product of two forward lobes is not the product of averages).
    centre = offsets.to(dtype) * h
    centre_norm = centre.norm(dim=-1, keepdim=True)
    u_centre = torch.where(centre_norm > 0, centre / centre_norm.clamp_min(1e-12), torch.zeros_like(centre))
    i0 = int(torch.nonzero(offsets.abs().sum(1) == 0)[0])
    self_w = inv_r2[i0]  # (S,) sub-voxel dV / r^2 of the receiving voxel
    self_u = unit[i0]  # (S, 3)
    # the end phases of each hop integrated over the hop's sub-voxels (as for the 2nd order): a
    # forward lobe changes a lot across a near voxel
    a1 = (inv_r2 * p((unit * r).sum(-1))).sum(1)  # hop o1 ending at P
    a2 = (inv_r2 * p((unit * s).sum(-1))).sum(1)  # hop o2 starting at the sun-lit voxel
    self_eye = (self_w * p((self_u * r).sum(-1)) * p(u_centre @ self_u.t())).sum(-1) * a2  # o1 = 0
    self_first = (self_w * p((self_u * s).sum(-1)) * p(u_centre @ self_u.t())).sum(-1)  # o2 = 0
    both = (self_w[:, None] * self_w[None, :] * p((self_u * s).sum(-1))[None, :]
            * p(self_u @ self_u.t()) * p((self_u * r).sum(-1))[:, None]).sum()

    # the middle vertex of near hops: its phase p(u1 . u2) changes across a near voxel as much as the
    # end phases do, so where a hop is near (|o|_inf <= 2) it is integrated over that hop's
    # sub-voxels together with the hop's end phase (T1: o1 near, T2: o2 near), and over both hops'
    # sub-voxels where both are near (T3); far hops keep the voxel-centre direction
    inf = offsets.abs().max(1).values
    near = torch.nonzero((inf <= 2) & (torch.arange(offsets.shape[0]) != i0)).squeeze(1)
    near_index = torch.full((offsets.shape[0],), -1, dtype=torch.long)
    near_index[near] = torch.arange(near.numel())
    # (2^3 sub-voxels per near offset here: the tables couple all N directions with them; 4^3 for the
    # face neighbours costs ~6x more, for the cumulus's 3rd order 0.0544 instead of 0.0519 of the
    # MC total, MC 0.056: measured, docs/multiple-scattering.md)
    pts_m, vol_m = _subvoxel_points(offsets[near], h, 2, dtype, m_face=2)
    valid = vol_m > 0  # (A, S): the sub-voxels each near offset really has
    seg = torch.arange(near.numel())[:, None].expand_as(valid)[valid]  # (K,) owning offset of each point
    d_m = pts_m.norm(dim=-1).clamp_min(1e-9)
    u_all = pts_m / d_m[..., None]
    w_m = vol_m / d_m**2
    u_sub = u_all[valid]  # (K, 3)
    e1 = (w_m * p((u_all * r).sum(-1)))[valid]  # hop o1 ending at P
    e2 = (w_m * p((u_all * s).sum(-1)))[valid]  # hop o2 starting at the sun-lit voxel
    A, K = near.numel(), seg.numel()
    mid_c = p(u_sub @ u_centre.t())  # (K, N): middle phase, near sub-voxel vs far centre direction
    T1 = torch.zeros(A, mid_c.shape[1], dtype=dtype).index_add(0, seg, e1[:, None] * mid_c)  # (A, N)
    T2 = torch.zeros(A, mid_c.shape[1], dtype=dtype).index_add(0, seg, e2[:, None] * mid_c).t()  # (N, A)
    both_near = e1[:, None] * p(u_sub @ u_sub.t()) * e2[None, :]  # (K, K)
    T3 = torch.zeros(A, A, dtype=dtype).index_add(
        1, seg, torch.zeros(A, K, dtype=dtype).index_add(0, seg, both_near))  # (A, A)

    def pair_weight(j1: torch.Tensor, j2: torch.Tensor) -> torch.Tensor:
        shape = torch.broadcast_shapes(j1.shape, j2.shape)
        j1e, j2e = j1.expand(shape), j2.expand(shape)
        n1, n2 = near_index[j1e], near_index[j2e]
        k1, k2 = n1.clamp_min(0), n2.clamp_min(0)
        w = a1[j1e] * a2[j2e] * p((u_centre[j1e] * u_centre[j2e]).sum(-1))
        w = torch.where((n1 >= 0) & (n2 < 0), T1[k1, j2e] * a2[j2e], w)
        w = torch.where((n1 < 0) & (n2 >= 0), a1[j1e] * T2[j1e, k2], w)
        w = torch.where((n1 >= 0) & (n2 >= 0), T3[k1, k2], w)
        w = torch.where(j1e == i0, self_eye[j2e], w)
        w = torch.where(j2e == i0, a1[j1e] * self_first[j1e], w)
        return torch.where((j1e == i0) & (j2e == i0), both.expand(shape), w)

    return w2, pair_weight


def _quantised(x: torch.Tensor, digits: int = 3) -> torch.Tensor:
    return torch.round(x.detach() * 10**digits) / 10**digits


def build_reference_pattern(
    mean_extinction: float,
    spacing: tuple[float, float, float],
    sun_direction: torch.Tensor,
    view_direction: torch.Tensor,
    albedo: torch.Tensor | float,
    g: torch.Tensor | float,
    phase_model: str = "cornette_shanks",
    rayleigh_fraction: torch.Tensor | float = 0.05,
    size: int = 11,
    ratio: float = 0.8,
    max_order: int = 3,
    chunk: int = 2_000_000,
) -> ReferencePattern:
    """Step 1: evaluate all 2nd and 3rd order paths in the uniform sample space and keep the best.

    The returned weights are differentiable in ``albedo``, ``g``, ``rayleigh_fraction`` and the
    directions. The choice of kept paths is discrete: it is made with g and the directions rounded to
    3 decimals, so that small changes (an optimiser step, a gradient check) keep the same paths."""
    dtype = torch.float64 if torch.as_tensor(albedo).dtype == torch.float64 else torch.float32
    dev = sun_direction.device
    h = torch.tensor(spacing, dtype=dtype)
    s = (sun_direction / sun_direction.norm()).to(dtype).cpu()
    r = (view_direction / view_direction.norm()).to(dtype).cpu()
    albedo_t = torch.as_tensor(albedo, dtype=dtype).cpu()
    g_t = torch.as_tensor(g, dtype=dtype).cpu()
    rf = torch.as_tensor(rayleigh_fraction, dtype=dtype).cpu()
    sig = float(mean_extinction)
    n = size // 2
    ax = torch.arange(-n, n + 1)
    offsets = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)  # (N, 3) includes 0
    N = offsets.shape[0]
    centre = offsets.to(dtype) * h
    dist_c = centre.norm(dim=-1)

    s_q = _quantised(s)
    with torch.no_grad():
        rank_w2, rank_pair = _path_weights(offsets, h, _quantised(g_t), _quantised(rf), phase_model,
                                           s_q, _quantised(r), dtype)
        # contribution in the uniform space: sun attenuation relative to P, attenuation between voxels
        # (one exponent: s . o <= |o|, so it is <= 0 and cannot overflow, even at 100 km^-1)
        contrib2 = rank_w2 * sig * torch.exp(sig * ((centre * s_q).sum(-1) - dist_c))
        order2 = torch.argsort(contrib2, descending=True)
        cum2 = torch.cumsum(contrib2[order2], 0)
        total2 = float(cum2[-1])
        k2 = int(torch.searchsorted(cum2, ratio * total2).item()) + 1
        keep2 = order2[:k2]
    w2_all, pair_weight = _path_weights(offsets, h, g_t, rf, phase_model, s, r, dtype)
    w2 = albedo_t**2 * w2_all[keep2]
    stats = dict(ratio=ratio, sample_space=f"{size}^3", mean_extinction_per_km=sig, paths2=N, kept2=k2,
                 kept2_share=float(cum2[k2 - 1] / total2), total2_uniform=total2)
    if max_order < 3:
        empty = torch.zeros(0, 3, dtype=torch.long)
        return ReferencePattern(offsets[keep2].to(dev), w2.to(dev), empty, empty, torch.zeros(0, dtype=dtype), stats)

    rows = max(1, chunk // N)
    best_vals: list[torch.Tensor] = []
    best_first: list[torch.Tensor] = []
    best_second: list[torch.Tensor] = []
    total3 = 0.0
    all_j = torch.arange(N)
    with torch.no_grad():
        for start in range(0, N, rows):
            j1 = torch.arange(start, min(N, start + rows))
            o_sum = (offsets[j1][:, None, :] + offsets[None]).to(dtype) * h  # P2 - P (km)
            # one exponent, <= 0 by the triangle inequality (two factors exp(+a) exp(-b) overflowed to
            # inf x 0 = nan in float32 at 90 km^-1: a tau-100 slab's 3rd order came out 1e11x too bright)
            c3 = (rank_pair(j1[:, None], all_j[None, :]) * sig**2
                  * torch.exp(sig * ((o_sum * s_q).sum(-1) - dist_c[j1][:, None] - dist_c[None])))
            total3 += float(c3.sum())
            flat = c3.reshape(-1)
            v, idx = torch.topk(flat, min(flat.numel(), 200_000))
            best_vals.append(v)
            best_first.append(idx // N + start)
            best_second.append(idx % N)
        vals = torch.cat(best_vals)
        first = torch.cat(best_first)
        second = torch.cat(best_second)
        order3 = torch.argsort(vals, descending=True)
        cum3 = torch.cumsum(vals[order3], 0)
        k3 = min(int(torch.searchsorted(cum3, ratio * total3).item()) + 1, vals.numel())
        sel = order3[:k3]
        i1, i2 = first[sel], second[sel]
    w3 = albedo_t**3 * pair_weight(i1, i2)
    kept_vox = torch.cat([offsets[keep2], offsets[i1], offsets[i1] + offsets[i2]])
    stats.update(paths3=N * N, kept3=k3, kept3_share=float(cum3[k3 - 1] / total3) if total3 > 0 else 0.0,
                 total3_uniform=total3,
                 adaptive_size=[int(x) for x in (kept_vox.max(0).values - kept_vox.min(0).values + 1)])
    return ReferencePattern(offsets[keep2].to(dev), w2.to(dev), offsets[i1].to(dev), offsets[i2].to(dev),
                            w3.to(dev), stats)


class _Shifter:
    """Shifted views of a field padded with zeros: ``shift(o)[P] = field[P + o]``."""

    def __init__(self, field: torch.Tensor, pad: int):
        self.pad = pad
        self.shape = field.shape
        self.padded = F.pad(field, (pad,) * 6)

    def __call__(self, o) -> torch.Tensor:
        p = self.pad
        x, y, z = (int(v) for v in o)
        nx, ny, nz = self.shape
        return self.padded[p + x : p + x + nx, p + y : p + y + ny, p + z : p + z + nz]


def segment_optical_depth(sigma_shift: _Shifter, offset, spacing) -> torch.Tensor:
    """Optical depth from voxel P + offset to voxel P for every P: the segment length times the mean
    extinction at max(|o|_inf, 1) points along it (midpoint rule, points rounded to voxels)."""
    o = torch.tensor([int(v) for v in offset], dtype=torch.float64)
    length = float((o * torch.tensor(spacing, dtype=torch.float64)).norm())
    if length == 0:
        return None  # type: ignore[return-value]
    n = max(int(o.abs().max()), 1)
    acc: Any = 0  # a tensor after the first step
    for k in range(n):
        q = torch.round(o * (k + 0.5) / n).long().tolist()
        acc = acc + sigma_shift(q)
    return acc * (length / n)


def apply_reference_pattern(
    extinction: torch.Tensor,
    sun_transmittance: torch.Tensor,
    spacing: tuple[float, float, float],
    pattern: ReferencePattern,
    n1: int | None = None,
    seed: int = 0,
    correction: str = "rescale",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Step 2: 2nd and 3rd order source J2, J3 (nx, ny, nz) per unit sun irradiance.

    correction: "rescale" divides the kept-path sum by r's realised share (so a uniform cloud gets its
    full 2nd/3rd order) and by n1/n2 for the stochastic selection; "paper" applies the paper's
    printed I r n2 / n1; "none" uses the kept paths as they are.
    """
    pad = int(max(pattern.offsets2.abs().max().item() if pattern.offsets2.numel() else 0,
                  (pattern.offsets3_first + pattern.offsets3_second).abs().max().item() if pattern.weight3.numel() else 0,
                  pattern.offsets3_first.abs().max().item() if pattern.weight3.numel() else 0)) + 1
    sig = _Shifter(extinction, pad)
    source = _Shifter(extinction * sun_transmittance, pad)
    atten_cache: dict[tuple, torch.Tensor | float] = {}
    lit_cache: dict[tuple, torch.Tensor] = {}

    def atten(o) -> torch.Tensor | float:
        """exp(-tau) from P + o to P, for every P (cached per offset)."""
        key = tuple(int(v) for v in o)
        if key not in atten_cache:
            t = segment_optical_depth(sig, key, spacing)
            atten_cache[key] = 1.0 if t is None else torch.exp(-t)
        return atten_cache[key]

    def lit(o) -> torch.Tensor:
        """sigma T_sun at P + o, attenuated to P: the once-scattered light that reaches P from P + o."""
        key = tuple(int(v) for v in o)
        if key not in lit_cache:
            lit_cache[key] = source(key) * atten(key)
        return lit_cache[key]

    gen = torch.Generator().manual_seed(seed)

    def choose(count: int) -> tuple[torch.Tensor, float]:
        if n1 is None or n1 >= count:
            return torch.arange(count), 1.0
        return torch.randperm(count, generator=gen)[:n1], count / n1

    def factor(share: float, stochastic: float) -> float:
        if correction == "rescale":
            return stochastic / max(share, 1e-12)
        if correction == "paper":  # I r n2 / n1 as printed in the paper
            return pattern.stats["ratio"] * stochastic
        if correction == "none":
            return stochastic
        raise ValueError(f"correction must be 'rescale', 'paper' or 'none', got {correction!r}")

    idx2, st2 = choose(pattern.weight2.numel())
    j2 = torch.zeros_like(extinction)
    for i in idx2.tolist():
        j2 = j2 + pattern.weight2[i] * lit(pattern.offsets2[i].tolist())
    j2 = j2 * factor(pattern.stats["kept2_share"], st2)

    j3 = torch.zeros_like(extinction)
    if pattern.weight3.numel():
        idx3, st3 = choose(pattern.weight3.numel())
        # group by the first offset o1: J3(P) = sum_o1 sigma(P+o1) e^-tau_o1(P) inner_o1(P+o1)
        groups: dict[tuple, list[int]] = {}
        for i in idx3.tolist():
            groups.setdefault(tuple(pattern.offsets3_first[i].tolist()), []).append(i)
        for o1, members in groups.items():
            inner: Any = 0  # a tensor after the first member
            for i in members:
                inner = inner + pattern.weight3[i] * lit(pattern.offsets3_second[i].tolist())
            inner_shift = _Shifter(inner, pad)
            j3 = j3 + sig(o1) * atten(o1) * inner_shift(o1)
        j3 = j3 * factor(pattern.stats["kept3_share"], st3)
    return j2, j3
