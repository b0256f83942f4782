"""Sky light on the cloud, paper section 3.5, eq. 7:

    I_v(lambda) = sum_l t_l integral_{omega_l} F(theta) I_sky(omega, lambda) d omega = sum_l t_l I_l(lambda).

The sphere of incoming directions is split into K sky elements (a partition by nearest element
direction: the 6 axis directions, plus the 8 cube corners (K = 14), the 12 edge diagonals (K = 18)
or both (K = 26)); optionally one more element, a cone around the sun, takes the directions closest
to the sun and uses the sun's transmittance (the paper: "the attenuation in the sun's direction stored
at each voxel can be utilized"). For each view direction r (camera -> scene) the element's
phase-weighted integrated intensity is ``I_l = integral_{omega_l} p(dot(w, r)) L_sky(w) dw`` (numerical
quadrature over the element with the phase function at the exact angle of every quadrature node;
``w`` points towards the sky, so dot(w, r) is the scattering-angle cosine). The transmittance t_l
from every voxel towards element l is one slice sweep (``forward.transmittance.optical_depth_towards``,
O(voxels), exact along axes and diagonals of cubic voxels). The first-order sky source added to the
ray march is ``J_sky = albedo * sum_l t_l I_l`` (the renderer multiplies by the extinction).

Quadrature: a cube map with ``quadrature_size`` x ``quadrature_size`` texels per face, each texel
weighted by its exact solid angle (the weights sum to 4 pi to rounding) and assigned to its nearest
element; within ``cap_deg`` of the view direction, where a forward-peaked cloud phase function puts
most of its weight, the texels are replaced by a finer polar grid around the view direction (exact
cell solid angles; each node again assigned to its nearest element). The phase function is
renormalised on the quadrature (its discrete integral over the sphere is made exactly 1), so a
uniform sky of radiance L gives ``sum_l I_l = L`` exactly for any phase function, g and view
direction, and energy is conserved however peaked the phase function is.

Sky radiance sources: anything with a ``radiance(directions) -> (..., 3)`` method
(``forward.atmosphere.AtmosphereSky``), a callable ``directions -> (..., 3)``, or a
``forward.lights.ConstantSky`` (whose ``radiance`` is a (3,) tensor, with ``ground_radiance``, when
given, for directions below the horizon) -- see ``as_radiance_function``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from forward.grid import GridSpec
from forward.lights import Medium
from forward.phase import phase_function
from forward.transmittance import optical_depth_towards
from forward.types import Float, Int, ScalarLike, Tensor, Vector3, Volume

#: a sky as a function: unit directions towards the sky (..., 3) -> RGB radiance (..., 3)
RadianceFunction = Callable[[Float[Tensor, "*batch 3"]], Float[Tensor, "*batch 3"]]

SUPPORTED_K = (6, 14, 18, 26)


def _element_directions(K: int) -> list[tuple[float, float, float]]:
    axes = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    corners = [(sx, sy, sz) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    edges: list[tuple[int, int, int]] = []
    for a, b in ((0, 1), (0, 2), (1, 2)):
        for sa in (1, -1):
            for sb in (1, -1):
                e = [0, 0, 0]
                e[a], e[b] = sa, sb
                edges.append((e[0], e[1], e[2]))
    if K == 6:
        dirs = axes
    elif K == 14:
        dirs = axes + corners
    elif K == 18:
        dirs = axes + edges
    elif K == 26:
        dirs = axes + edges + corners
    else:
        raise ValueError(f"sky_elements: K must be one of {SUPPORTED_K}, got {K}")
    out = []
    for v in dirs:
        n = math.sqrt(sum(c * c for c in v))
        out.append((v[0] / n, v[1] / n, v[2] / n))
    return out


def cube_map_quadrature(n: int, dtype=None, device=None) -> tuple[Float[Tensor, "Q 3"], Float[Tensor, " Q"]]:
    """Texel-centre directions (6 n^2, 3) of a cube map with n x n texels per face and their exact
    solid angles (6 n^2,) (sum = 4 pi)."""
    dtype = dtype or torch.get_default_dtype()
    e = torch.linspace(-1.0, 1.0, n + 1, dtype=torch.float64)
    c = 0.5 * (e[1:] + e[:-1])

    def area(x, y):
        return torch.atan2(x * y, torch.sqrt(x * x + y * y + 1.0))

    x0, x1 = e[:-1][:, None], e[1:][:, None]
    y0, y1 = e[:-1][None, :], e[1:][None, :]
    omega = (area(x1, y1) - area(x0, y1) - area(x1, y0) + area(x0, y0)).reshape(-1)  # (n^2,)
    a, b = torch.meshgrid(c, c, indexing="ij")
    a, b = a.reshape(-1), b.reshape(-1)
    one = torch.ones_like(a)
    faces = [
        torch.stack((one, a, b), -1), torch.stack((-one, a, b), -1),
        torch.stack((a, one, b), -1), torch.stack((a, -one, b), -1),
        torch.stack((a, b, one), -1), torch.stack((a, b, -one), -1),
    ]
    d = torch.cat(faces, 0)
    d = d / d.norm(dim=-1, keepdim=True)
    w = omega.repeat(6)
    return d.to(dtype=dtype, device=device), w.to(dtype=dtype, device=device)


@dataclass
class SkyElements:
    """K sky elements: unit ``directions`` (K, 3) towards the sky, ``solid_angles`` (K,) (sum 4 pi).

    ``sun_cone_cos`` > -1 when the last element is a cone around the sun (direction = the sun's).
    ``quadrature(n)`` gives the cube-map nodes (Q, 3), their solid angles (Q,) and the element each
    belongs to (Q,) (nearest element direction; inside the sun cone: the sun element)."""

    directions: Float[Tensor, "K 3"]
    solid_angles: Float[Tensor, " K"]
    sun_cone_cos: float = -2.0
    base_count: int = 0
    _quad: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def count(self) -> int:
        return int(self.directions.shape[0])

    def assign(self, dirs: Float[Tensor, "Q 3"]) -> Int[Tensor, " Q"]:
        """Element index (Q,) of each direction (Q, 3)."""
        base = self.directions[: self.base_count].to(dirs.dtype)
        idx = (dirs @ base.T).argmax(-1)
        if self.sun_cone_cos > -1.5:
            sun = self.directions[-1].to(dirs.dtype)
            idx = torch.where(dirs @ sun >= self.sun_cone_cos, torch.full_like(idx, self.count - 1), idx)
        return idx

    def quadrature(self, n: int, dtype=None,
                   device=None) -> tuple[Float[Tensor, "Q 3"], Float[Tensor, " Q"], Int[Tensor, " Q"]]:
        """The cube-map nodes (Q, 3) with n x n texels per face, their solid angles (Q,) and the
        element of each (Q,) (cached per n, dtype and device)."""
        dtype = dtype or self.directions.dtype
        device = device if device is not None else self.directions.device
        key = (n, dtype, str(device))
        if key not in self._quad:
            d, w = cube_map_quadrature(n, dtype, device)
            self._quad[key] = (d, w, self.assign(d))
        return self._quad[key]


def sky_elements(K: int = 26, sun_direction: Vector3 | None = None, sun_cone_deg: float = 15.0,
                 solid_angle_resolution: int = 96, dtype=None, device=None) -> SkyElements:
    """The K sky elements (K in 6, 14, 18, 26), plus a cone of half-angle ``sun_cone_deg`` around
    ``sun_direction`` as element K when it is given (so K + 1 elements then; its transmittance is the
    sun's). Solid angles from a ``solid_angle_resolution``^2-per-face cube-map quadrature (K = 6:
    exactly 4 pi / 6 each)."""
    dtype = dtype or torch.get_default_dtype()
    dirs = torch.tensor(_element_directions(K), dtype=dtype, device=device)
    cone = -2.0
    if sun_direction is not None:
        s = torch.as_tensor(sun_direction, dtype=dtype, device=device).detach()
        s = s / s.norm()
        dirs = torch.cat((dirs, s[None]), 0)
        cone = math.cos(math.radians(sun_cone_deg))
    el = SkyElements(dirs, torch.zeros(dirs.shape[0], dtype=dtype, device=device), cone, K)
    d, w, idx = el.quadrature(solid_angle_resolution, torch.float64, None)
    sa = torch.zeros(dirs.shape[0], dtype=torch.float64).index_add_(0, idx.cpu(), w.cpu())
    el.solid_angles = sa.to(dtype=dtype, device=device)
    el._quad.clear()
    return el


def as_radiance_function(sky) -> RadianceFunction:
    """A function directions (..., 3) -> radiance (..., 3) for a sky given as an object with a
    ``radiance`` method, a callable, or a ``ConstantSky``-like object whose ``radiance`` is a tensor
    (uniform; ``ground_radiance``, if not None, used where the direction points below the horizon)."""
    rad = getattr(sky, "radiance", None)
    if callable(rad):
        return rad
    if rad is not None:
        L = torch.as_tensor(rad)
        G = getattr(sky, "ground_radiance", None)

        def constant(directions: torch.Tensor) -> torch.Tensor:
            up = L.to(dtype=directions.dtype, device=directions.device).expand(*directions.shape[:-1], 3)
            if G is None:
                return up
            down = torch.as_tensor(G).to(dtype=directions.dtype, device=directions.device).expand_as(up)
            return torch.where(directions[..., 2:3] < 0, down, up)

        return constant
    if callable(sky):
        return sky
    raise TypeError(f"cannot use {type(sky).__name__} as a sky: need radiance(directions), a callable or a ConstantSky")


def _view_frames(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors (V, 3) completing each view direction r (V, 3) to an orthonormal frame."""
    a = torch.zeros_like(r)
    use_x = r[:, 2].abs() > 0.9
    a[:, 0] = use_x.to(r.dtype)
    a[:, 2] = (~use_x).to(r.dtype)
    e1 = torch.linalg.cross(r, a)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(r, e1)
    return e1, e2


def cap_quadrature(cap_deg: float, n_theta: int, n_phi: int, dtype=None,
                   device=None) -> tuple[Float[Tensor, " n_theta"], Float[Tensor, " n_phi"], Float[Tensor, " n_theta"]]:
    """Polar product quadrature of the cap of half-angle ``cap_deg`` around +z: cell-centre angles
    theta (n_theta,) (cell edges quadratic in the index: dense at the pole, where a forward-peaked
    phase function is large), azimuths phi (n_phi,), and the exact cell solid angles (n_theta,)."""
    dtype = dtype or torch.get_default_dtype()
    tc = math.radians(cap_deg)
    edges = tc * (torch.arange(n_theta + 1, dtype=torch.float64) / n_theta) ** 2
    theta = 0.5 * (edges[1:] + edges[:-1])
    omega = (torch.cos(edges[:-1]) - torch.cos(edges[1:])) * (2.0 * math.pi / n_phi)
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * (2.0 * math.pi / n_phi)
    return (theta.to(dtype=dtype, device=device), phi.to(dtype=dtype, device=device),
            omega.to(dtype=dtype, device=device))


def _cap_nodes(cap_deg: float, size: tuple[int, int], dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Cap nodes around +z (C, 3) and their solid angles (C,)."""
    theta, phi, omega = cap_quadrature(cap_deg, size[0], size[1], dtype, device)
    ct, st = torch.cos(theta)[:, None], torch.sin(theta)[:, None]
    n_p = phi.shape[0]
    local = torch.stack(((st * torch.cos(phi)).expand(-1, n_p), (st * torch.sin(phi)).expand(-1, n_p),
                         ct.expand(-1, n_p)), -1).reshape(-1, 3)
    return local, omega[:, None].expand(-1, n_p).reshape(-1)


def element_intensities(view_directions: Float[Tensor, "*batch 3"], sky_radiance_fn, elements: SkyElements,
                        g: ScalarLike = 0.85, phase_model: str = "cornette_shanks",
                        rayleigh_fraction: ScalarLike = 0.05, quadrature_size: int = 24,
                        cap_deg: float = 25.0, cap_size: tuple[int, int] = (16, 24),
                        sun_direction: Vector3 | None = None, sun_cap_deg: float = 20.0,
                        sun_cap_size: tuple[int, int] = (12, 24), chunk: int = 1024) -> Float[Tensor, "*batch K 3"]:
    """Phase-weighted integrated sky intensity of every element towards every view direction.

    Args:
        view_directions: (..., 3) unit camera-ray directions (camera -> scene).
        sky_radiance_fn: the sky (see ``as_radiance_function``), radiance RGB per direction.
        elements: from ``sky_elements``.
        g, phase_model, rayleigh_fraction: the cloud phase function (``forward.phase.phase_function``);
            ``g`` and ``rayleigh_fraction`` are scalars (numbers or 0-d tensors, differentiable).
        quadrature_size: cube-map texels per face edge (6 n^2 nodes) for the whole sphere.
        cap_deg, cap_size: around each view direction, where a forward-peaked phase function puts
            most of its weight, the cube-map nodes are replaced by a finer polar grid of
            (n_theta, n_phi) cells out to ``cap_deg`` (0 switches this off). Each cap node belongs to
            its nearest element like any other direction.
        sun_direction, sun_cap_deg, sun_cap_size: the same refinement around the sun, where an
            atmosphere sky has its sharp aerosol glow; the direction defaults to the sky object's
            ``sun_direction`` attribute when it has one (``AtmosphereSky``), else no sun cap. Nodes
            of the view cap take precedence where the two caps overlap.
    Returns:
        (..., K, 3): I_l = integral over element l of p(dot(w, r)) L_sky(w) dw, the phase function
        renormalised on the quadrature so that it integrates to exactly 1. Differentiable w.r.t. the
        sky radiance (hence the sun direction through an ``AtmosphereSky``), g and rayleigh_fraction.
        Accuracy (docs/sky.md; g = 0.85, an ``AtmosphereSky`` at sun elevation 3 and 17 degrees, 200
        random views, against a converged quadrature): with the defaults the sum over elements is
        within 1 % (median) / 3 % (95th percentile) / 4.6 % (worst), the per-element split within
        2 % (median, L1); cost ~0.3 ms per view direction on one CPU core.
    """
    fn = as_radiance_function(sky_radiance_fn)
    r = view_directions
    dtype, device = r.dtype, r.device
    lead = r.shape[:-1]
    r = r.reshape(-1, 3)
    d, w, idx = elements.quadrature(quadrature_size, dtype, device)
    Lq = fn(d).to(dtype)  # (Q, 3)
    K = elements.count
    onehot = torch.nn.functional.one_hot(idx, K).to(dtype)  # (Q, K)
    M = (onehot[:, :, None] * Lq[:, None, :]).reshape(d.shape[0], K * 3)  # (Q, 3K)
    use_cap = cap_deg > 0 and cap_size[0] > 0 and cap_size[1] > 0
    if use_cap:
        local, omega_cap = _cap_nodes(cap_deg, cap_size, dtype, device)  # (C, 3), (C,)
        cos_cap = math.cos(math.radians(cap_deg))
        p_cap = phase_function(local[:, 2], g, phase_model, rayleigh_fraction) * omega_cap
    if sun_direction is None:
        sun_direction = getattr(sky_radiance_fn, "sun_direction", None)
    use_sun = sun_direction is not None and sun_cap_deg > 0 and sun_cap_size[0] > 0 and sun_cap_size[1] > 0
    if use_sun:
        # (not detached: the sun cap moves with the sun, so gradients see the quadrature it uses)
        sd = torch.as_tensor(sun_direction).to(dtype=dtype, device=device).reshape(1, 3)
        sd = sd / sd.norm()
        sl, s_omega = _cap_nodes(sun_cap_deg, sun_cap_size, dtype, device)
        f1, f2 = _view_frames(sd)
        s_dirs = sl[:, 0:1] * f1 + sl[:, 1:2] * f2 + sl[:, 2:3] * sd  # (S, 3)
        cos_sun = math.cos(math.radians(sun_cap_deg))
        L_sun = fn(s_dirs).to(dtype)  # (S, 3)
        oh_sun = torch.nn.functional.one_hot(elements.assign(s_dirs), K).to(dtype)  # (S, K)
        M_sun = (oh_sun[:, :, None] * L_sun[:, None, :]).reshape(-1, K * 3)
        in_sun_cap = (d @ sd[0].detach()) >= cos_sun  # cube nodes replaced by the sun cap
    outs = []
    for a in range(0, r.shape[0], chunk):
        rv = r[a:a + chunk]
        cos = (rv @ d.T).clamp(-1.0, 1.0)  # (V, Q)
        p = phase_function(cos, g, phase_model, rayleigh_fraction) * w
        if use_cap:
            p = torch.where(cos >= cos_cap, torch.zeros_like(p), p)
        if use_sun:
            p = torch.where(in_sun_cap[None, :], torch.zeros_like(p), p)
        total = p.sum(-1, keepdim=True)
        I = (p @ M).reshape(-1, K, 3)
        if use_sun:
            cs = (rv @ s_dirs.T).clamp(-1.0, 1.0)  # (V, S)
            ps = phase_function(cs, g, phase_model, rayleigh_fraction) * s_omega
            if use_cap:
                ps = torch.where(cs >= cos_cap, torch.zeros_like(ps), ps)
            I = I + (ps @ M_sun).reshape(-1, K, 3)
            total = total + ps.sum(-1, keepdim=True)
        if use_cap:
            e1, e2 = _view_frames(rv)
            cd = (local[None, :, 0:1] * e1[:, None] + local[None, :, 1:2] * e2[:, None]
                  + local[None, :, 2:3] * rv[:, None])  # cap nodes in world space (V, C, 3)
            V, C = cd.shape[0], cd.shape[1]
            Lc = fn(cd.reshape(-1, 3)).to(dtype).reshape(V, C, 3)
            ic = elements.assign(cd.reshape(-1, 3)).reshape(V, C)
            oh = torch.nn.functional.one_hot(ic, K).to(dtype)  # (V, C, K)
            I = I + torch.einsum("c,vck,vcd->vkd", p_cap, oh, Lc)
            total = total + p_cap.sum()
        outs.append(I / total[:, :, None])
    out = torch.cat(outs, 0) if outs else torch.zeros(0, K, 3, dtype=dtype, device=device)
    return out.reshape(*lead, K, 3)


def element_transmittances(extinction: Volume, spec: GridSpec, elements: SkyElements) -> Float[Tensor, "K nx ny nz"]:
    """Transmittance (K, nx, ny, nz) from every voxel centre towards every element direction through
    the cloud (one O(voxels) slice sweep per direction; the sun element, if any, along the sun)."""
    return torch.stack([torch.exp(-optical_depth_towards(extinction, spec, elements.directions[k]))
                        for k in range(elements.count)], 0)


def sky_first_order_source(transmittances: Float[Tensor, " K *batch"], intensities: Float[Tensor, "*#batch K 3"],
                           albedo: ScalarLike) -> Float[Tensor, "*batch 3"]:
    """``albedo * sum_l t_l I_l``: the single-scattered sky light radiance source J_sky (..., 3).

    ``transmittances`` is (K, *B) (e.g. the voxel grid or samples along rays), ``intensities`` is
    (*B', K, 3) with B' broadcastable against B (e.g. one set per ray: give it shape (R, 1, K, 3) for
    transmittances (K, R, S)). The renderer multiplies J_sky by the extinction."""
    t = transmittances.movedim(0, -1)[..., None]  # (*B, K, 1)
    return albedo * (t * intensities).sum(-2)


__all__ = [
    "SUPPORTED_K", "SkyElements", "sky_elements", "cube_map_quadrature", "cap_quadrature", "as_radiance_function",
    "element_intensities", "element_transmittances", "sky_first_order_source", "sky_light_terms",
]


def sky_light_terms(extinction: Volume, spec: GridSpec, medium: Medium, sky, view_directions: Float[Tensor, "V 3"],
                    K: int) -> tuple[Float[Tensor, "Kp nx ny nz"], Float[Tensor, "V Kp 3"]]:
    """The two factors of the first-order sky light (paper eq. 7), J_sky = sum_l I_l(view) t_l(x):
    per-voxel transmittances t (K', nx, ny, nz) towards every element (exact O(voxels) sweeps) and
    albedo x element intensities (V, K', 3) for V view directions (V, 3) (unit, camera -> scene).
    The renderer evaluates the intensities on a grid of view directions across the image
    (``RenderSettings.sky_view_grid``; the paper uses the central ray for every pixel). When the sky
    has a sun direction (the atmosphere's sky), an extra element around the sun carries the aureole
    with the sun's transmittance (K' = K + 1)."""
    dtype, device = extinction.dtype, extinction.device
    sun_dir = getattr(sky, "sun_direction", None)
    elements = sky_elements(K, sun_direction=sun_dir, dtype=dtype, device=device)
    intensities = element_intensities(view_directions.to(dtype), as_radiance_function(sky), elements, g=medium.g,
                                      phase_model=medium.phase_model, rayleigh_fraction=medium.rayleigh_fraction,
                                      sun_direction=sun_dir).to(dtype)  # (V, K', 3)
    albedo = torch.as_tensor(medium.albedo, dtype=dtype, device=device)
    return element_transmittances(extinction, spec, elements), albedo * intensities
