"""Unbiased Monte Carlo reference for the cloud renderer: a vectorised volumetric path tracer on the
density grid, and an exact 1-D plane-parallel slab Monte Carlo.

Both estimate the same radiative-transfer equation as the deterministic renderer, with the same
conventions (see ``forward``): km, extinction km^-1 = ``medium.extinction_scale`` x density, the
phase functions of ``forward.phase`` normalised to 1 over the sphere, ``Sun.direction`` towards the
sun with ``Sun.irradiance`` on a plane normal to the beam, ``ConstantSky`` uniform radiance (the
``ground_radiance`` replaces it for directions with z < 0, i.e. for light arriving from below).

``render_reference`` (grid path tracer, backward from the camera)
    * extinction field: trilinear interpolation of the voxel values (``forward.grid.sample_grid``)
      inside the grid box and 0 outside it (the box is where the renderer clips its rays); with
      ``periodic_xy`` the grid is repeated laterally (the interpolation wraps around in x and y) and
      only the z faces bound the medium, so a laterally uniform grid is an infinite slab;
    * free flight by **delta tracking** against a global majorant (the largest voxel value: a
      trilinear interpolant never exceeds it), so the distance sampling is exact;
    * at every real collision (a scattering of order n): throughput x albedo, **next-event
      estimation** towards the sun (a delta light, so NEE is the only way to reach it) with a
      **ratio-tracking** transmittance, then a new direction sampled exactly from the phase
      function (so the phase / pdf weight is 1);
    * a path that leaves the medium after n scatterings picks up the sky radiance in its direction
      (order n); order 0 (the sky seen through the cloud) uses the ratio-tracking transmittance of
      the camera ray instead of the binary delta-tracking escape (same expectation, less noise);
    * optional Russian roulette on the throughput and on the shadow-ray transmittance (both
      unbiased: survivors are divided by their survival probability).

``slab_radiance`` (infinite homogeneous slab, optical-depth coordinates, no grid)
    * photons enter the top with the collimated beam, **forced collisions** (every flight is sampled
      from the exponential truncated to the slab and the weight carries the probability of colliding
      before the boundary; the escaping part is scored analytically), implicit absorption (weight x
      albedo at each scattering), Russian roulette on small weights;
    * the radiance leaving the slab in a direction v (propagation direction) is estimated at every
      collision by the **local (next-event-to-direction) estimator**
      ``mu0 * w * albedo * p(d . v) * exp(-tau_to_boundary / |v_z|) / |v_z|``;
    * hemispherical reflectance / transmittance per order are scored at each scattering as the
      probability ``exp(-tau_to_boundary)`` of escaping before the next collision.

Every estimator here is unbiased for the chosen settings, except for the cap ``max_bounces`` (a
safety net reached with negligible probability when Russian roulette is on; a path that reaches it
is counted in ``MonteCarloResult.truncated_paths``). Randomness comes from one ``torch.Generator``
seeded with ``settings.seed``, so a run is reproducible for fixed settings (and device).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from forward.camera import PinholeCamera
from forward.grid import DensityGrid, GridSpec, sample_grid
from forward.lights import ConstantSky, Medium, Sun
from forward.phase import phase_function, sample_henyey_greenstein
from forward.types import Float, Image, ImageMap, Tensor

__all__ = [
    "MonteCarloSettings",
    "MonteCarloResult",
    "render_reference",
    "slab_radiance",
    "sample_phase_cosine",
    "sample_rayleigh",
    "scatter_directions",
    "grid_optical_depth",
]


# ---------------------------------------------------------------------------------------------------
# sampling helpers
# ---------------------------------------------------------------------------------------------------


def _rand(n: int, gen: torch.Generator, dtype, device) -> torch.Tensor:
    return torch.rand(n, generator=gen, dtype=dtype, device=device)


def _exp1(n: int, gen: torch.Generator, dtype, device) -> torch.Tensor:
    """Standard exponential variates (mean 1)."""
    return -torch.log1p(-_rand(n, gen, dtype, device))


def sample_rayleigh(u: Float[Tensor, "*batch"]) -> Float[Tensor, "*batch"]:
    """Exact inverse-CDF samples of cos(theta) for the Rayleigh phase function 3 (1 + mu^2) / (16 pi)
    from uniform ``u`` in [0, 1) (any shape).

    The CDF on [-1, 1] is (mu^3 + 3 mu + 4) / 8; Cardano's formula for mu^3 + 3 mu - 2 s = 0 with
    s = 4 u - 2 gives mu = A - 1 / A, A = cbrt(s + sqrt(s^2 + 1))."""
    s = 4.0 * u - 2.0
    a = torch.pow(s + torch.sqrt(s * s + 1.0), 1.0 / 3.0)  # s + sqrt(s^2+1) > 0 always
    return (a - 1.0 / a).clamp(-1.0, 1.0)


def _sample_lobe(n: int, g: float, model: str, gen, dtype, device) -> torch.Tensor:
    if model == "henyey_greenstein":
        return sample_henyey_greenstein(_rand(n, gen, dtype, device), g).clamp(-1.0, 1.0)
    if model == "isotropic":
        return 1.0 - 2.0 * _rand(n, gen, dtype, device)
    if model == "rayleigh":
        return sample_rayleigh(_rand(n, gen, dtype, device))
    if model == "cornette_shanks":
        # CS / HG(same g) = 3 (1 + mu^2) / (2 (2 + g^2)) <= 3 / (2 + g^2): rejection from HG with
        # acceptance probability (1 + mu^2) / 2 (about 0.9 for g = 0.85). Exact.
        out = torch.empty(n, dtype=dtype, device=device)
        todo = torch.arange(n, device=device)
        while todo.numel() > 0:
            m = todo.numel()
            mu = sample_henyey_greenstein(_rand(m, gen, dtype, device), g).clamp(-1.0, 1.0)
            acc = _rand(m, gen, dtype, device) * 2.0 < 1.0 + mu * mu
            out[todo[acc]] = mu[acc]
            todo = todo[~acc]
        return out
    raise ValueError(f"unknown phase model {model!r}")


def sample_phase_cosine(
    n: int,
    g: float,
    model: str,
    rayleigh_fraction: float,
    generator: torch.Generator,
    dtype=torch.float64,
    device=None,
) -> Float[Tensor, " n"]:
    """``n`` exact samples (n,) of the scattering-angle cosine from
    ``forward.phase.phase_function(., g, model, rayleigh_fraction)``: the Rayleigh lobe with
    probability ``rayleigh_fraction`` (exact inverse CDF), else the model lobe (HG inverse CDF,
    Cornette-Shanks by rejection from HG). The pdf of the result is exactly the phase function, so
    path weights need no phase / pdf factor."""
    mu = _sample_lobe(n, g, model, generator, dtype, device)
    if rayleigh_fraction > 0.0 and model != "rayleigh":
        pick = _rand(n, generator, dtype, device) < rayleigh_fraction
        k = int(pick.sum())
        if k:
            mu[pick] = sample_rayleigh(_rand(k, generator, dtype, device))
    return mu


def scatter_directions(d: Float[Tensor, "n 3"], cos_theta: Float[Tensor, " n"],
                       u_phi: Float[Tensor, " n"]) -> Float[Tensor, "n 3"]:
    """Rotate unit directions ``d`` (n, 3) by polar angle acos(cos_theta) and azimuth 2 pi u_phi
    (``cos_theta``, ``u_phi`` (n,); branchless orthonormal basis of Duff et al. 2017); unit
    directions (n, 3)."""
    x, y, z = d.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    b1 = torch.stack((1.0 + sign * x * x * a, sign * b, -sign * x), -1)
    b2 = torch.stack((b, sign + y * y * a, -y), -1)
    sin_t = torch.sqrt((1.0 - cos_theta * cos_theta).clamp(min=0.0))
    phi = 2.0 * math.pi * u_phi
    out = cos_theta[:, None] * d + sin_t[:, None] * (torch.cos(phi)[:, None] * b1 + torch.sin(phi)[:, None] * b2)
    return out / out.norm(dim=-1, keepdim=True)


def _as_float(x) -> float:
    if isinstance(x, torch.Tensor):
        if x.numel() != 1:
            raise ValueError("the Monte Carlo reference needs a scalar phase parameter (g, rayleigh_fraction)")
        return float(x.detach().reshape(-1)[0])
    return float(x)


# ---------------------------------------------------------------------------------------------------
# grid path tracer
# ---------------------------------------------------------------------------------------------------


@dataclass
class MonteCarloSettings:
    """Settings of ``render_reference``.

    Attributes:
        samples_per_pixel: paths per pixel.
        max_order: orders 0 .. max_order - 1 are reported separately; ``per_order[max_order]`` holds
            every order >= max_order (so ``per_order.sum(0) == radiance``).
        seed: seed of the ``torch.Generator``.
        russian_roulette: roulette on the path throughput (below ``rr_threshold``, after
            ``rr_min_order`` scatterings) and on shadow-ray transmittance (below ``rr_threshold``).
        periodic_xy: repeat the grid laterally (infinite in x, y; bounded by the z faces).
        batch_size: paths traced at once (memory ~ a few hundred bytes per path).
        truncate_at_max_order: stop paths after ``max_order`` scatterings (then the last entry is
            exactly order ``max_order`` and ``radiance`` misses the higher orders; cheap low orders).
        max_bounces: safety cap on scatterings per path (counted in ``truncated_paths``).
        dtype: floating type for the tracer (float64 by default).
        device: device for the computation (default: the grid's device).
    """

    samples_per_pixel: int = 256
    max_order: int = 4
    seed: int = 0
    russian_roulette: bool = True
    periodic_xy: bool = False
    batch_size: int = 1 << 17
    truncate_at_max_order: bool = False
    max_bounces: int = 100_000
    rr_threshold: float = 0.25
    rr_min_order: int = 2
    dtype: torch.dtype = torch.float64
    device: torch.device | str | None = None


@dataclass
class MonteCarloResult:
    """Output of ``render_reference``; radiance in the units of ``Sun.irradiance`` / sr."""

    radiance: Image  # all orders
    per_order: Float[Tensor, "orders H W 3"]  # orders = max_order + 1; last entry = orders >= max_order
    stderr: Image  # standard error of the mean of ``radiance``
    transmittance: ImageMap  # camera-ray transmittance through the medium
    per_order_stderr: Float[Tensor, "orders H W 3"]
    transmittance_stderr: ImageMap
    samples_per_pixel: int
    truncated_paths: int


class _Field:
    """Extinction (km^-1): trilinear grid interpolant inside the box, 0 outside; optionally periodic
    in x and y (the interpolation wraps across the lateral faces)."""

    def __init__(self, grid: DensityGrid, medium: Medium, periodic: bool, dtype, device):
        scale = medium.extinction_scale
        scale = scale.detach().to(device=device, dtype=dtype) if isinstance(scale, torch.Tensor) else float(scale)
        vals = (grid.values.detach().to(device=device, dtype=dtype) * scale).clamp(min=0.0)
        self.spec = grid.spec
        self.periodic = periodic
        self.lo = torch.tensor(grid.spec.lower, dtype=dtype, device=device)
        self.hi = torch.tensor(grid.spec.upper, dtype=dtype, device=device)
        if periodic:
            vals = torch.cat((vals[-1:], vals, vals[:1]), 0)
            vals = torch.cat((vals[:, -1:], vals, vals[:, :1]), 1)
            h = grid.spec.spacing
            lower = (grid.spec.lower[0] - h[0], grid.spec.lower[1] - h[1], grid.spec.lower[2])
            upper = (grid.spec.upper[0] + h[0], grid.spec.upper[1] + h[1], grid.spec.upper[2])
            shape = (grid.spec.shape[0] + 2, grid.spec.shape[1] + 2, grid.spec.shape[2])
            self.sample_spec = GridSpec(lower, upper, shape)
        else:
            self.sample_spec = grid.spec
        self.values = vals
        self.sigma_max = float(vals.max()) if vals.numel() else 0.0

    def sigma(self, p: torch.Tensor) -> torch.Tensor:
        if self.periodic:
            xy = self.lo[:2] + torch.remainder(p[:, :2] - self.lo[:2], self.hi[:2] - self.lo[:2])
            q = torch.cat((xy, p[:, 2:]), -1)
            inside = (p[:, 2] >= self.lo[2]) & (p[:, 2] <= self.hi[2])
        else:
            q = p
            inside = ((p >= self.lo) & (p <= self.hi)).all(-1)
        s = sample_grid(self.values, self.sample_spec, q)
        return torch.where(inside, s, torch.zeros_like(s))

    def interval(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(t_near, t_far) of rays with the medium's box (only the z slab when periodic)."""
        axes = [2] if self.periodic else [0, 1, 2]
        tn = torch.full(o.shape[:1], -math.inf, dtype=o.dtype, device=o.device)
        tf = torch.full(o.shape[:1], math.inf, dtype=o.dtype, device=o.device)
        for a in axes:
            da, oa = d[:, a], o[:, a]
            zero = da == 0
            safe = torch.where(zero, torch.ones_like(da), da)
            t1 = (self.lo[a] - oa) / safe
            t2 = (self.hi[a] - oa) / safe
            inside = (oa >= self.lo[a]) & (oa <= self.hi[a])
            lo_t = torch.where(zero, torch.where(inside, -math.inf, math.inf), torch.minimum(t1, t2))
            hi_t = torch.where(zero, torch.where(inside, math.inf, -math.inf), torch.maximum(t1, t2))
            tn = torch.maximum(tn, lo_t)
            tf = torch.minimum(tf, hi_t)
        return tn, tf


def _ratio_tracking(field: _Field, o, d, t_far, gen, rr: bool, rr_threshold: float) -> torch.Tensor:
    """Unbiased transmittance estimate along rays o + t d, t in [0, t_far] (ratio tracking)."""
    n = o.shape[0]
    T = torch.ones(n, dtype=o.dtype, device=o.device)
    if n == 0 or field.sigma_max <= 0.0:
        return T
    smax = field.sigma_max
    idx = torch.arange(n, device=o.device)
    t = torch.zeros(n, dtype=o.dtype, device=o.device)
    Ta = T.clone()
    oo, dd, tf = o, d, t_far
    while idx.numel() > 0:
        m = idx.numel()
        t = t + _exp1(m, gen, o.dtype, o.device) / smax
        out = t >= tf
        if out.any():
            T[idx[out]] = Ta[out]
            keep = ~out
            idx, t, Ta, oo, dd, tf = idx[keep], t[keep], Ta[keep], oo[keep], dd[keep], tf[keep]
            if idx.numel() == 0:
                break
        x = oo + t[:, None] * dd
        Ta = Ta * (1.0 - field.sigma(x) / smax)
        dead = Ta <= 0.0
        if rr:
            low = (Ta < rr_threshold) & ~dead
            if low.any():
                q = (Ta / rr_threshold).clamp(max=1.0)
                kill = low & (_rand(Ta.shape[0], gen, o.dtype, o.device) >= q)
                Ta = torch.where(low & ~kill, torch.full_like(Ta, rr_threshold), Ta)
                dead = dead | kill
        if dead.any():
            T[idx[dead]] = 0.0
            keep = ~dead
            idx, t, Ta, oo, dd, tf = idx[keep], t[keep], Ta[keep], oo[keep], dd[keep], tf[keep]
    return T


def _sky(sky: ConstantSky, d: torch.Tensor) -> torch.Tensor:
    """Radiance (n, 3) arriving along a path whose (tracing) direction is d: the sky point seen in d."""
    rad = sky.radiance.detach().to(device=d.device, dtype=d.dtype).expand(d.shape[0], 3)
    if sky.ground_radiance is None:
        return rad
    gr = sky.ground_radiance.detach().to(device=d.device, dtype=d.dtype).expand(d.shape[0], 3)
    return torch.where(d[:, 2:3] < 0, gr, rad)


def grid_optical_depth(grid: DensityGrid, medium: Medium, origins: Float[Tensor, "n 3"], directions: Float[Tensor, "n 3"],
                       n_steps: int = 20000, periodic_xy: bool = False) -> Float[Tensor, " n"]:
    """Deterministic optical depth (n,) (float64) of the path tracer's extinction field along rays
    (n, 3), by the midpoint rule with ``n_steps`` steps over the ray's interval with the box (for
    tests)."""
    dtype = torch.float64
    field = _Field(grid, medium, periodic_xy, dtype, origins.device)
    o, d = origins.to(dtype).reshape(-1, 3), directions.to(dtype).reshape(-1, 3)
    tn, tf = field.interval(o, d)
    tn = tn.clamp(min=0.0)
    length = (tf - tn).clamp(min=0.0)
    s = (torch.arange(n_steps, dtype=dtype, device=o.device) + 0.5) / n_steps
    t = tn[:, None] + s[None, :] * length[:, None]
    x = o[:, None, :] + t[..., None] * d[:, None, :]
    sig = field.sigma(x.reshape(-1, 3)).reshape(t.shape)
    return sig.sum(-1) * length / n_steps


def render_reference(
    grid: DensityGrid,
    medium: Medium,
    sun: Sun,
    sky: ConstantSky,
    camera: PinholeCamera,
    settings: MonteCarloSettings | None = None,
) -> MonteCarloResult:
    """Unbiased Monte Carlo image of the grid cloud lit by the sun and a constant sky.

    Returns a ``MonteCarloResult`` with radiance (H, W, 3) of all orders, ``per_order``
    (max_order + 1, H, W, 3) where entry n < max_order is the light scattered exactly n times (order 0
    = the sky seen through the cloud, attenuated; the sun disc itself is a delta and is not imaged)
    and the last entry all orders >= max_order, the per-pixel standard error of the mean, and the
    camera-ray transmittance (H, W). Nothing here is differentiable (inputs are detached)."""
    st = settings or MonteCarloSettings()
    device = torch.device(st.device) if st.device is not None else grid.values.device
    dtype = st.dtype
    gen = torch.Generator(device=device)
    gen.manual_seed(int(st.seed))
    field = _Field(grid, medium, st.periodic_xy, dtype, device)
    smax = field.sigma_max

    albedo = torch.as_tensor(medium.albedo, dtype=dtype).detach().to(device).reshape(-1)
    albedo = albedo.expand(3) if albedo.numel() == 1 else albedo
    g = _as_float(medium.g)
    rf = _as_float(medium.rayleigh_fraction)
    model = medium.phase_model
    s_dir = sun.direction.detach().to(device=device, dtype=dtype)
    s_dir = s_dir / s_dir.norm()
    e_sun = sun.irradiance.detach().to(device=device, dtype=dtype).reshape(3)

    origins, dirs = camera.generate_rays()
    H, W = dirs.shape[:2]
    P = H * W
    origins = origins.detach().to(device=device, dtype=dtype).reshape(P, 3)
    dirs = dirs.detach().to(device=device, dtype=dtype).reshape(P, 3)
    spp = int(st.samples_per_pixel)
    K = int(st.max_order)
    if K < 1:
        raise ValueError("max_order must be >= 1")

    rad_sum = torch.zeros(P, 3, dtype=dtype, device=device)
    rad_sq = torch.zeros(P, 3, dtype=dtype, device=device)
    ord_sum = torch.zeros((K + 1) * P, 3, dtype=dtype, device=device)
    ord_sq = torch.zeros((K + 1) * P, 3, dtype=dtype, device=device)
    trans_sum = torch.zeros(P, dtype=dtype, device=device)
    trans_sq = torch.zeros(P, dtype=dtype, device=device)
    truncated = 0

    total_paths = P * spp
    for start in range(0, total_paths, st.batch_size):
        stop = min(total_paths, start + st.batch_size)
        B = stop - start
        pix = torch.arange(start, stop, device=device) // spp
        o = origins[pix]
        d = dirs[pix]
        tn, tf = field.interval(o, d)
        tn = tn.clamp(min=0.0)
        hit = tf > tn
        path_total = torch.zeros(B, 3, dtype=dtype, device=device)
        # per-path per-order contributions (a path can add to one order bin several times: sun + sky)
        path_order = torch.zeros(B, K + 1, 3, dtype=dtype, device=device)

        # order 0: sky through the cloud, ratio-tracked camera transmittance
        T_cam = torch.ones(B, dtype=dtype, device=device)
        hi = torch.nonzero(hit).squeeze(-1)
        if hi.numel():
            entry = o[hi] + tn[hi, None] * d[hi]
            T_cam[hi] = _ratio_tracking(field, entry, d[hi], tf[hi] - tn[hi], gen, st.russian_roulette, st.rr_threshold)
        c0 = T_cam[:, None] * _sky(sky, d)
        path_order[:, 0] += c0
        trans_sum.index_add_(0, pix, T_cam)
        trans_sq.index_add_(0, pix, T_cam * T_cam)

        # scattered orders
        idx = hi
        if idx.numel() and smax > 0.0:
            pos = o[idx] + tn[idx, None] * d[idx]
            dd = d[idx]
            t = torch.zeros(idx.numel(), dtype=dtype, device=device)
            t_far = tf[idx] - tn[idx]
            thr = torch.ones(idx.numel(), 3, dtype=dtype, device=device)
            order = torch.zeros(idx.numel(), dtype=torch.long, device=device)
            while idx.numel() > 0:
                m = idx.numel()
                t = t + _exp1(m, gen, dtype, device) / smax
                esc = t >= t_far
                if esc.any():
                    e = esc & (order > 0)
                    if e.any():
                        c = thr[e] * _sky(sky, dd[e])
                        path_order[idx[e], order[e].clamp(max=K)] += c
                    keep = ~esc
                    idx, pos, dd, t, t_far, thr, order = (a[keep] for a in (idx, pos, dd, t, t_far, thr, order))
                    m = idx.numel()
                    if m == 0:
                        break
                x = pos + t[:, None] * dd
                real = _rand(m, gen, dtype, device) * smax < field.sigma(x)
                if not real.any():
                    continue
                r = torch.nonzero(real).squeeze(-1)
                xr, dr = x[r], dd[r]
                order_r = order[r] + 1
                thr_r = thr[r] * albedo
                # next-event estimation towards the sun
                cos_sun = (dr * s_dir).sum(-1)
                ph = phase_function(cos_sun, g, model, rf)
                s_rep = s_dir.expand(r.numel(), 3)
                _, tfs = field.interval(xr, s_rep)
                Tsun = _ratio_tracking(field, xr, s_rep, tfs.clamp(min=0.0), gen, st.russian_roulette, st.rr_threshold)
                c = thr_r * (ph * Tsun)[:, None] * e_sun
                path_order[idx[r], order_r.clamp(max=K)] += c
                # new direction, exact phase sampling
                mu = sample_phase_cosine(r.numel(), g, model, rf, gen, dtype, device)
                dn = scatter_directions(dr, mu, _rand(r.numel(), gen, dtype, device))
                _, tfn = field.interval(xr, dn)
                alive = torch.ones(r.numel(), dtype=torch.bool, device=device)
                if st.russian_roulette:
                    q = (thr_r.max(-1).values / st.rr_threshold).clamp(max=1.0)
                    low = (q < 1.0) & (order_r >= st.rr_min_order)
                    if low.any():
                        surv = _rand(r.numel(), gen, dtype, device) < q
                        alive = alive & (~low | surv)
                        thr_r = torch.where(low[:, None], thr_r / q.clamp(min=1e-300)[:, None], thr_r)
                if st.truncate_at_max_order:
                    alive = alive & (order_r < K)
                capped = order_r >= st.max_bounces
                if capped.any():
                    truncated += int((capped & alive).sum())
                    alive = alive & ~capped
                pos[r], dd[r], t[r], t_far[r], thr[r], order[r] = xr, dn, 0.0, tfn.clamp(min=0.0), thr_r, order_r
                if not alive.all():
                    keep = torch.ones(m, dtype=torch.bool, device=device)
                    keep[r[~alive]] = False
                    idx, pos, dd, t, t_far, thr, order = (a[keep] for a in (idx, pos, dd, t, t_far, thr, order))

        path_total = path_order.sum(1)
        rad_sum.index_add_(0, pix, path_total)
        rad_sq.index_add_(0, pix, path_total * path_total)
        flat = (torch.arange(K + 1, device=device)[None, :] * P + pix[:, None]).reshape(-1)
        po = path_order.reshape(-1, 3)
        ord_sum.index_add_(0, flat, po)
        ord_sq.index_add_(0, flat, po * po)

    n = float(spp)
    mean = rad_sum / n
    var = (rad_sq / n - mean * mean).clamp(min=0.0) * (n / max(n - 1.0, 1.0))
    ord_mean = ord_sum / n
    ord_var = (ord_sq / n - ord_mean * ord_mean).clamp(min=0.0) * (n / max(n - 1.0, 1.0))
    t_mean = trans_sum / n
    t_var = (trans_sq / n - t_mean * t_mean).clamp(min=0.0) * (n / max(n - 1.0, 1.0))
    return MonteCarloResult(
        radiance=mean.reshape(H, W, 3),
        per_order=ord_mean.reshape(K + 1, H, W, 3),
        stderr=torch.sqrt(var / n).reshape(H, W, 3),
        transmittance=t_mean.reshape(H, W),
        per_order_stderr=torch.sqrt(ord_var / n).reshape(K + 1, H, W, 3),
        transmittance_stderr=torch.sqrt(t_var / n).reshape(H, W),
        samples_per_pixel=spp,
        truncated_paths=truncated,
    )


# ---------------------------------------------------------------------------------------------------
# 1-D plane-parallel slab
# ---------------------------------------------------------------------------------------------------


def slab_radiance(
    tau: float,
    albedo: float,
    g: float,
    phase_model: str = "henyey_greenstein",
    mu0: float = 1.0,
    view_mus=(),
    view_phis=(),
    n_photons: int = 200_000,
    seed: int = 0,
    max_order: int = 4,
    *,
    rayleigh_fraction: float = 0.0,
    all_orders: bool = True,
    batch_size: int = 1 << 18,
    rr_threshold: float = 0.1,
    max_bounces: int = 1_000_000,
    device=None,
    dtype=torch.float64,
) -> dict:
    """Exact Monte Carlo for a homogeneous plane-parallel slab of optical depth ``tau`` lit at the top
    by a collimated beam of unit irradiance on a plane normal to the beam, travelling downwards with
    direction cosine ``mu0`` (sun zenith angle acos(mu0)) and azimuth 0. No reflecting ground.

    Directions are **propagation** directions, as in DISORT: ``view_mus[i] > 0`` is light leaving the
    top upwards (reflected), ``< 0`` light leaving the bottom downwards (transmitted, diffuse only);
    ``view_phis[i]`` (radians) is the azimuth of that propagation direction relative to the beam's
    propagation azimuth (so mu = mu0, phi = pi is exact back-scattering towards the sun and
    mu = -mu0, phi = 0 the beam's own direction). ``view_mus`` and ``view_phis`` are paired.

    Orders: index n < max_order of a ``*_per_order`` array is light scattered exactly n times, index
    ``max_order`` all orders >= max_order (so each per-order array sums to its total). With
    ``all_orders=False`` photons stop after ``max_order`` scatterings (cheap low orders; totals then
    miss the higher orders).

    Returns a dict of float64 CPU tensors:
        radiance, radiance_stderr (V,); radiance_per_order, radiance_per_order_stderr (max_order+1, V)
        (radiance per unit incident irradiance, sr^-1);
        reflectance, transmittance (diffuse, i.e. scattered) and their ``*_stderr``, per order
        ``reflectance_per_order`` / ``transmittance_per_order`` (+ ``_stderr``), hemispherical flux
        ratios relative to the incident flux mu0 (``transmittance_per_order[0]`` is the unscattered
        beam, so that array sums to ``total_transmittance``); ``direct_transmittance``
        exp(-tau / mu0) (exact), ``total_transmittance`` = diffuse + direct; plus the inputs and
        ``n_photons``, ``truncated_photons``.
    """
    if not (0.0 < mu0 <= 1.0):
        raise ValueError("mu0 must lie in (0, 1]")
    if tau <= 0:
        raise ValueError("tau must be positive")
    device = torch.device(device) if device is not None else torch.device("cpu")
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    vm = torch.as_tensor(view_mus, dtype=dtype, device=device).reshape(-1)
    vp = torch.as_tensor(view_phis, dtype=dtype, device=device).reshape(-1)
    if vm.shape != vp.shape:
        raise ValueError("view_mus and view_phis must have the same length")
    if (vm == 0).any() or (vm.abs() > 1).any():
        raise ValueError("view mus must be in [-1, 1] and non-zero")
    V = vm.numel()
    K = int(max_order)
    if K < 1:
        raise ValueError("max_order must be >= 1")
    sin_v = torch.sqrt((1.0 - vm * vm).clamp(min=0.0))
    vdir = torch.stack((sin_v * torch.cos(vp), sin_v * torch.sin(vp), vm), -1)  # (V, 3)
    up_v = vm > 0
    inv_abs_v = 1.0 / vm.abs()

    d0 = torch.tensor([math.sqrt(max(0.0, 1.0 - mu0 * mu0)), 0.0, -mu0], dtype=dtype, device=device)
    tau_f = float(tau)
    direct = math.exp(-tau_f / mu0)
    p_hit0 = -math.expm1(-tau_f / mu0)

    zeros = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
    rad_sum, rad_sq = zeros(V), zeros(V)
    rad_o, rad_o_sq = zeros(K + 1, V), zeros(K + 1, V)
    R_sum, R_sq, T_sum, T_sq = zeros(()), zeros(()), zeros(()), zeros(())
    R_o, R_o_sq, T_o, T_o_sq = zeros(K + 1), zeros(K + 1), zeros(K + 1), zeros(K + 1)
    truncated = 0

    for start in range(0, n_photons, batch_size):
        N = min(batch_size, n_photons - start)
        # per-photon accumulators (for the standard errors of the totals and of the tail bin)
        acc_rad = zeros(N, V)
        acc_R, acc_T = zeros(N), zeros(N)
        tail_rad, tail_R, tail_T = zeros(N, V), zeros(N), zeros(N)
        idx = torch.arange(N, device=device)
        d = d0.expand(N, 3).clone()
        w = torch.full((N,), p_hit0, dtype=dtype, device=device)
        # first (forced) collision along the beam, optical path s in [0, tau / mu0]
        s = -torch.log1p(-_rand(N, gen, dtype, device) * p_hit0)
        t = (s * mu0).clamp(0.0, tau_f)  # optical depth below the top
        order = 0
        while idx.numel() > 0:
            order += 1
            b = min(order, K)
            n = idx.numel()
            # local estimate of the radiance leaving in each view direction
            cos_v = d @ vdir.T  # (n, V)
            ph = phase_function(cos_v, g, phase_model, rayleigh_fraction)
            tv = torch.where(up_v[None, :], t[:, None], tau_f - t[:, None]) * inv_abs_v[None, :]
            c = (mu0 * albedo) * w[:, None] * ph * torch.exp(-tv) * inv_abs_v[None, :]
            acc_rad[idx] += c
            if order < K:
                rad_o[b] += c.sum(0)
                rad_o_sq[b] += (c * c).sum(0)
            else:
                tail_rad[idx] += c
            # scatter
            w = w * albedo
            mu = sample_phase_cosine(n, g, phase_model, rayleigh_fraction, gen, dtype, device)
            d = scatter_directions(d, mu, _rand(n, gen, dtype, device))
            dz = d[:, 2]
            up = dz > 0
            dist = torch.where(up, t, tau_f - t)
            az = dz.abs()
            tb = torch.where(az > 0, dist / torch.where(az > 0, az, torch.ones_like(az)), torch.full_like(dist, math.inf))
            p_esc = torch.exp(-tb)
            esc = w * p_esc
            eR = torch.where(up, esc, torch.zeros_like(esc))
            eT = esc - eR
            acc_R[idx] += eR
            acc_T[idx] += eT
            if order < K:
                R_o[b] += eR.sum()
                R_o_sq[b] += (eR * eR).sum()
                T_o[b] += eT.sum()
                T_o_sq[b] += (eT * eT).sum()
            else:
                tail_R[idx] += eR
                tail_T[idx] += eT
            p_hit = -torch.expm1(-tb)
            w = w * p_hit
            s = -torch.log1p(-_rand(n, gen, dtype, device) * p_hit)
            t = (t - dz * s).clamp(0.0, tau_f)
            # Russian roulette
            alive = w > 0
            low = w < rr_threshold
            if low.any():
                surv = _rand(n, gen, dtype, device) * rr_threshold < w
                alive = alive & (~low | surv)
                w = torch.where(low, torch.full_like(w, rr_threshold), w)
            if not all_orders and order >= K:
                alive = torch.zeros_like(alive)
            if order >= max_bounces:
                truncated += int(alive.sum())
                alive = torch.zeros_like(alive)
            if not alive.all():
                idx, d, w, t = idx[alive], d[alive], w[alive], t[alive]
        rad_sum += acc_rad.sum(0)
        rad_sq += (acc_rad * acc_rad).sum(0)
        R_sum += acc_R.sum()
        R_sq += (acc_R * acc_R).sum()
        T_sum += acc_T.sum()
        T_sq += (acc_T * acc_T).sum()
        rad_o[K] += tail_rad.sum(0)
        rad_o_sq[K] += (tail_rad * tail_rad).sum(0)
        R_o[K] += tail_R.sum()
        R_o_sq[K] += (tail_R * tail_R).sum()
        T_o[K] += tail_T.sum()
        T_o_sq[K] += (tail_T * tail_T).sum()

    nf = float(n_photons)

    def mean_err(s1, s2):
        m = s1 / nf
        var = (s2 / nf - m * m).clamp(min=0.0) * (nf / max(nf - 1.0, 1.0))
        return m.cpu(), torch.sqrt(var / nf).cpu()

    out = {}
    out["radiance"], out["radiance_stderr"] = mean_err(rad_sum, rad_sq)
    out["radiance_per_order"], out["radiance_per_order_stderr"] = mean_err(rad_o, rad_o_sq)
    out["reflectance"], out["reflectance_stderr"] = mean_err(R_sum, R_sq)
    out["transmittance"], out["transmittance_stderr"] = mean_err(T_sum, T_sq)
    out["reflectance_per_order"], out["reflectance_per_order_stderr"] = mean_err(R_o, R_o_sq)
    out["transmittance_per_order"], out["transmittance_per_order_stderr"] = mean_err(T_o, T_o_sq)
    out["transmittance_per_order"][0] = direct  # the unscattered beam, exact (diffuse T has none)
    out["transmittance_per_order_stderr"][0] = 0.0
    out["direct_transmittance"] = torch.tensor(direct, dtype=torch.float64)
    out["total_transmittance"] = out["transmittance"] + direct
    out.update(tau=tau_f, albedo=float(albedo), g=float(g), phase_model=phase_model, mu0=float(mu0),
               rayleigh_fraction=float(rayleigh_fraction), view_mus=vm.cpu(), view_phis=vp.cpu(),
               n_photons=int(n_photons), max_order=K, truncated_photons=truncated)
    return out
