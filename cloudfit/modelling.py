"""Fractal metaball clouds after Nishita, Dobashi & Nakamae (SIGGRAPH 1996), section 4.

The paper arranges a few large metaballs into the basic shape of a cloud, extracts the isosurface of
their field with marching cubes, triangulates it and spawns new, smaller balls inside the triangles at
random positions with random radii; it repeats this on the new surface, making the radius smaller the
further a triangle is from the cloud's centre so that small balls form the fringe, and limits growth
where a triangle's normal points downward, which gives flat bottoms, bumpy tops and clouds that grow
upward. This module does exactly that, deterministically for a given seed:

* ``base_balls(cloud_type, seed)`` draws the few large balls of a preset cloud type;
* ``grow_levels(...)`` returns the balls after each growth level (level 0 = the base balls);
* ``grow_cloud(...)`` returns the final ``Metaballs``.

Units: lengths (centres, radii, heights) in km; density is dimensionless (the renderer multiplies it by
an extinction scale in km^-1). World +z is up. Only ``numpy.random.default_rng(seed)`` draws numbers.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from cloudfit.errors import CloudfitInputError
from forward.grid import DensityGrid, GridSpec
from forward.metaballs import KERNEL_COEFFS, grid_spec_for_metaballs, voxelize_metaballs

__all__ = [
    "CLOUD_TYPES",
    "CloudType",
    "GrowthConfig",
    "Metaballs",
    "ModellingError",
    "base_balls",
    "cloud_type_names",
    "grow",
    "grow_cloud",
    "grow_levels",
    "isosurface",
    "iso_radius_fraction",
]


class ModellingError(CloudfitInputError):
    """Bad modelling input: one line naming the parameter, what was expected, what was got and the fix."""


class _raw(str):
    """A description shown as is in an error's "got" part (not quoted)."""

    def __repr__(self) -> str:
        return str(self)


def _fail(param: str, expected: str, got: Any, fix: str) -> None:
    raise ModellingError(f"{param}: expected {expected}, got {got!r}; {fix}")


# --------------------------------------------------------------------------------------------------
# Metaballs
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Metaballs:
    """A set of metaballs: ``centres`` (B, 3) km, ``radii`` (B,) km (> 0), ``densities`` (B,) (>= 0).

    The arrays are float64 copies marked read-only, so a ``Metaballs`` is immutable."""

    centres: np.ndarray
    radii: np.ndarray
    densities: np.ndarray

    def __post_init__(self) -> None:
        c = np.array(self.centres, dtype=np.float64, copy=True)
        r = np.array(self.radii, dtype=np.float64, copy=True)
        d = np.array(self.densities, dtype=np.float64, copy=True)
        if c.ndim == 1 and c.size == 0:
            c = c.reshape(0, 3)
        if c.ndim != 2 or c.shape[1] != 3:
            _fail("centres", "an array of shape (B, 3) in km", _raw(f"shape {c.shape}"), "pass one (x, y, z) row per ball")
        b = c.shape[0]
        if r.shape != (b,):
            _fail("radii", f"an array of shape ({b},) in km", _raw(f"shape {r.shape}"), "pass one radius per ball")
        if d.shape != (b,):
            _fail("densities", f"an array of shape ({b},)", _raw(f"shape {d.shape}"), "pass one centre density per ball")
        for name, a in (("centres", c), ("radii", r), ("densities", d)):
            if not np.all(np.isfinite(a)):
                bad = int(np.argwhere(~np.isfinite(a.reshape(b, -1)).any(1))[0, 0])
                _fail(name, "finite numbers", _raw(f"{a[bad]} at ball {bad}"), "remove or fix the NaN/inf entries")
        if b and not np.all(r > 0):
            bad = int(np.argmin(r))
            _fail("radii", "positive radii in km", _raw(f"{r[bad]} at ball {bad}"), "give every ball a radius > 0")
        if b and not np.all(d >= 0):
            bad = int(np.argmin(d))
            _fail("densities", "densities >= 0", _raw(f"{d[bad]} at ball {bad}"), "use non-negative centre densities")
        for a in (c, r, d):
            a.setflags(write=False)
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "densities", d)

    def __len__(self) -> int:
        return int(self.radii.shape[0])

    def __repr__(self) -> str:
        if len(self) == 0:
            return "Metaballs(0 balls)"
        lo, hi = self.bounds()
        return (f"Metaballs({len(self)} balls, radii {self.radii.min():.3f}-{self.radii.max():.3f} km, "
                f"bounds {np.round(lo, 3).tolist()} - {np.round(hi, 3).tolist()} km)")

    def equals(self, other: "Metaballs") -> bool:
        """Exact (bitwise) equality of all three arrays."""
        return (isinstance(other, Metaballs) and np.array_equal(self.centres, other.centres)
                and np.array_equal(self.radii, other.radii) and np.array_equal(self.densities, other.densities))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (km) holding every ball's support: (lower (3,), upper (3,))."""
        if len(self) == 0:
            raise ModellingError("bounds: expected at least one ball, got 0; add balls before asking for bounds")
        r = self.radii[:, None]
        return (self.centres - r).min(0), (self.centres + r).max(0)

    def concat(self, other: "Metaballs") -> "Metaballs":
        return Metaballs(np.concatenate([self.centres, other.centres]), np.concatenate([self.radii, other.radii]),
                         np.concatenate([self.densities, other.densities]))

    def to_torch(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        """(centres (B, 3), radii (B,), densities (B,)) as torch tensors."""
        return tuple(torch.tensor(a, dtype=dtype, device=device) for a in (self.centres, self.radii, self.densities))

    def grid_spec(self, resolution: int = 96, margin_voxels: float = 1.0) -> GridSpec:
        """Cubic-voxel grid over the balls' support, ``resolution`` voxels along the longest axis."""
        c, r, _ = self.to_torch()
        return grid_spec_for_metaballs(c, r, resolution, margin_voxels)

    def voxelize(self, resolution: int = 96, dtype: torch.dtype = torch.float32, margin_voxels: float = 1.0) -> DensityGrid:
        """The density field on ``grid_spec(resolution)`` as a ``forward.grid.DensityGrid``."""
        spec = self.grid_spec(resolution, margin_voxels)
        c, r, d = self.to_torch(dtype)
        with torch.no_grad():
            return DensityGrid(voxelize_metaballs(c, r, d, spec), spec)


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _num(name: str, lo: float | None = None, hi: float | None = None, *, integer: bool = False,
         lo_open: bool = False, optional: bool = False, unit: str = "", doc: str = ""):
    """Field metadata: kind and limits, checked in ``GrowthConfig.__post_init__``."""
    return dict(name=name, lo=lo, hi=hi, integer=integer, lo_open=lo_open, optional=optional, unit=unit, doc=doc)


@dataclass(frozen=True)
class GrowthConfig:
    """Parameters of the fractal growth (section 4 of the paper). Lengths in km.

    Counts: ``n_balls`` (total including the base balls) fixes the count exactly; the new balls are
    split over the levels in the ratio 1 : level_growth : level_growth^2 ... When ``n_balls`` is None,
    each level spawns Poisson(``children_per_km2`` x weighted surface area) balls instead.
    """

    levels: int = field(default=3, metadata=_num("levels", 0, 12, integer=True, doc="growth levels after the base balls"))
    n_balls: int | None = field(default=None, metadata=_num("n_balls", 1, 100_000, integer=True, optional=True,
                                                            doc="total ball count (base + spawned); None: use children_per_km2"))
    children_per_km2: float = field(default=60.0, metadata=_num(
        "children_per_km2", 0, None, unit="km^-2", doc="new balls per km^2 of weighted surface, when n_balls is None"))
    level_growth: float = field(default=2.0, metadata=_num("level_growth", 0, None, lo_open=True,
                                                           doc="ratio of new balls at level l+1 to level l (with n_balls)"))
    radius_ratio: float = field(default=0.5, metadata=_num(
        "radius_ratio", 0, 1, lo_open=True, doc="child radius scale at level l = mean base radius x radius_ratio^l"))
    radius_jitter: float = field(default=0.3, metadata=_num("radius_jitter", 0, 0.95,
                                                            doc="radius drawn uniformly in scale x [1-j, 1+j]"))
    radius_shrink: float = field(default=0.5, metadata=_num(
        "radius_shrink", 0, 0.95, doc="radius x (1 - radius_shrink x d/d_max), d = normalised distance from the cloud centre"))
    density_ratio: float = field(default=0.85, metadata=_num("density_ratio", 0, 2, lo_open=True,
                                                             doc="child centre density = mean base density x density_ratio^l"))
    density_jitter: float = field(default=0.1, metadata=_num("density_jitter", 0, 0.95,
                                                             doc="density drawn uniformly in x [1-j, 1+j]"))
    normal_offset: float = field(default=0.2, metadata=_num(
        "normal_offset", -1, 1, doc="child centre moved along the outward normal by U(o-0.25, o+0.25) x its radius"))
    flat_bottom: float = field(default=0.8, metadata=_num(
        "flat_bottom", 0, 1,
        doc="0: spawn everywhere; 1: no spawning on downward triangles or below base_height, children lifted onto the base"))
    base_height: float = field(default=1.0, metadata=_num("base_height", None, None, unit="km", doc="cloud base altitude"))
    upward_bias: float = field(default=1.0, metadata=_num("upward_bias", 0, None,
                                                          doc="triangle weight x (1 + upward_bias x max(n_z, 0)): grow upward"))
    iso_level: float = field(default=0.1, metadata=_num("iso_level", 0, None, lo_open=True,
                                                        doc="density of the isosurface (the cloud surface)"))
    mc_resolution: int = field(default=64, metadata=_num("mc_resolution", 8, 512, integer=True,
                                                         doc="marching-cubes voxels along the longest axis"))

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            m = f.metadata
            v = getattr(self, f.name)
            rng = _range_text(m)
            if v is None and m["optional"]:
                continue
            if m["integer"]:
                if not _is_int(v):
                    _fail(f.name, f"an integer{rng}", v, f"pass e.g. {f.name}={f.default if f.default is not None else 300}")
                v = int(v)
            else:
                if not _is_real(v) or not math.isfinite(float(v)):
                    _fail(f.name, f"a finite number{rng}" + (f" in {m['unit']}" if m["unit"] else ""), v,
                          f"pass e.g. {f.name}={f.default}")
                v = float(v)
            lo, hi = m["lo"], m["hi"]
            if (lo is not None and (v < lo or (m["lo_open"] and v == lo))) or (hi is not None and v > hi):
                kind = "an integer" if m["integer"] else "a value"
                _fail(f.name, f"{kind}{rng}", v, f"choose a value{rng} (default {f.default})")
            object.__setattr__(self, f.name, v)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "GrowthConfig":
        """Build from a mapping; unknown keys are rejected with a message naming the key."""
        if not isinstance(data, Mapping):
            _fail("GrowthConfig", "a mapping of parameter names to values", type(data).__name__, "pass a dict")
        names = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key not in names:
                close = difflib.get_close_matches(str(key), names, n=1)
                hint = f"did you mean '{close[0]}'?" if close else "valid keys: " + ", ".join(names)
                raise ModellingError(f"GrowthConfig: unknown key {key!r} (expected one of {', '.join(names)}); {hint}")
        return cls(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "GrowthConfig":
        return self.from_dict({**self.to_dict(), **changes})


def _range_text(m: Mapping[str, Any]) -> str:
    lo, hi = m["lo"], m["hi"]
    if lo is not None and hi is not None:
        return f" in {'(' if m['lo_open'] else '['}{lo}, {hi}]"
    if lo is not None:
        return f" {'>' if m['lo_open'] else '>='} {lo}"
    if hi is not None:
        return f" <= {hi}"
    return ""


def _check_seed(seed: Any) -> int:
    if not _is_int(seed):
        _fail("seed", "an integer (numpy.random.default_rng seed)", seed, "pass an integer such as seed=3")
    if int(seed) < 0:
        _fail("seed", "a non-negative integer", int(seed), "pass an integer >= 0 such as seed=3")
    return int(seed)


# --------------------------------------------------------------------------------------------------
# Kernel helpers and isosurface
# --------------------------------------------------------------------------------------------------


def iso_radius_fraction(iso_level: float) -> float:
    """r/R at which one ball of centre density 1 has field ``iso_level`` (0 < iso < 1), solving the
    Wyvill kernel f(q) = iso for q = r^2/R^2 in [0, 1]."""
    if not (0.0 < iso_level < 1.0):
        _fail("iso_level", "a value in (0, 1) for a unit-density ball", iso_level, "use e.g. iso_level=0.1")
    a0, a1, a2, a3 = KERNEL_COEFFS
    roots = np.roots([a3, a2, a1, a0 - iso_level])
    q = [z.real for z in roots if abs(z.imag) < 1e-9 and -1e-12 <= z.real <= 1 + 1e-12]
    return math.sqrt(min(max(q[0], 0.0), 1.0))


class _single_thread:
    """Run torch on one intra-op thread inside the block: the growth's many small voxelisations are
    several times slower with a thread pool on a busy 2-core machine (measured 0.14 s vs 0.73 s per
    338-ball cumulus under load)."""

    def __enter__(self):
        self.prev = torch.get_num_threads()
        if self.prev != 1:
            torch.set_num_threads(1)

    def __exit__(self, *exc):
        if self.prev != 1:
            torch.set_num_threads(self.prev)
        return False


def isosurface(balls: Metaballs, iso_level: float = 0.1, resolution: int = 64):
    """Marching-cubes isosurface of the metaball field (scikit-image ``measure.marching_cubes``).

    Returns (vertices (V, 3) km, faces (F, 3) int, face_normals (F, 3) unit, outward,
    face_areas (F,) km^2, face_centroids (F, 3) km)."""
    from skimage import measure

    if len(balls) == 0:
        _fail("balls", "at least one metaball", 0, "start from base balls")
    c, r, d = balls.to_torch(torch.float64)
    with torch.no_grad(), _single_thread():
        spec = grid_spec_for_metaballs(c, r, resolution, 1.5)
        field_ = voxelize_metaballs(c, r, d, spec).numpy()
    fmax = float(field_.max())
    if not fmax > iso_level:
        _fail("iso_level", f"a value below the field maximum {fmax:.4g} on the {resolution}-voxel grid",
              iso_level, "lower iso_level or raise the ball densities / mc_resolution")
    h = spec.spacing
    verts, faces, vnormals, _ = measure.marching_cubes(field_, level=iso_level, spacing=h, allow_degenerate=False)
    verts = verts + np.asarray(spec.lower) + 0.5 * np.asarray(h)  # voxel centres sit at lower + (i + 0.5) h
    tri = verts[faces]  # (F, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    keep = norm > 0
    faces, tri, cross, norm = faces[keep], tri[keep], cross[keep], norm[keep]
    normals = cross / norm[:, None]
    # orient outward: skimage's vertex normals follow the descending field (from inside to outside)
    outward = vnormals[faces].sum(1)
    sign = np.where((normals * outward).sum(1) < 0, -1.0, 1.0)
    normals = normals * sign[:, None]
    return verts, faces, normals, 0.5 * norm, tri.mean(1)


# --------------------------------------------------------------------------------------------------
# Growth
# --------------------------------------------------------------------------------------------------

# At flat_bottom = 1, triangles whose normal points more than 30 degrees below the horizontal
# (n_z <= -0.5) spawn nothing; in between the weight falls linearly in -n_z.
_DOWNWARD_FULL = 0.5


def _triangle_weights(normals: np.ndarray, centroids: np.ndarray, cfg: GrowthConfig) -> np.ndarray:
    nz = normals[:, 2]
    w = 1.0 - cfg.flat_bottom * np.clip(-nz / _DOWNWARD_FULL, 0.0, 1.0)
    w = w * np.where(centroids[:, 2] < cfg.base_height, 1.0 - cfg.flat_bottom, 1.0)
    w = w * (1.0 + cfg.upward_bias * np.clip(nz, 0.0, None))
    return np.clip(w, 0.0, None)


def _level_counts(n_new: int, levels: int, growth: float) -> list[int]:
    """Split n_new balls over levels in the ratio 1 : g : g^2 ... (largest remainder, exact total)."""
    share = np.array([growth**l for l in range(levels)], dtype=np.float64)
    share = share / share.sum() * n_new
    counts = np.floor(share).astype(int)
    rest = n_new - int(counts.sum())
    order = np.argsort(-(share - counts), kind="stable")
    counts[order[:rest]] += 1
    return counts.tolist()


def _cloud_frame(balls: Metaballs) -> tuple[np.ndarray, np.ndarray]:
    """Cloud centre (mass-weighted mean of the ball centres, weight d R^3) and half extent (km)."""
    w = balls.densities * balls.radii**3
    w = w / w.sum() if w.sum() > 0 else np.full(len(balls), 1.0 / len(balls))
    centre = (balls.centres * w[:, None]).sum(0)
    lo, hi = balls.bounds()
    half = np.maximum((hi - lo) / 2.0, 1e-6)
    return centre, half


def _empty() -> Metaballs:
    return Metaballs(np.zeros((0, 3)), np.zeros(0), np.zeros(0))


def _spawn(balls: Metaballs, base: Metaballs, level: int, n_new: int | None, cfg: GrowthConfig,
           rng: np.random.Generator) -> Metaballs:
    """One growth level: new balls inside the triangles of the current isosurface."""
    verts, faces, normals, areas, centroids = isosurface(balls, cfg.iso_level, cfg.mc_resolution)
    w = areas * _triangle_weights(normals, centroids, cfg)
    total = float(w.sum())
    if n_new is None:
        n_new = int(rng.poisson(cfg.children_per_km2 * total))
    if n_new == 0:
        return _empty()
    if not total > 0:
        _fail("flat_bottom", "a surface with some triangles allowed to spawn",
              _raw(f"{cfg.flat_bottom} (every triangle faces down or lies below base_height {cfg.base_height} km)"),
              "lower flat_bottom or base_height")
    tri = rng.choice(len(w), size=n_new, p=w / total)
    # uniform point in each chosen triangle (fold the unit square onto the triangle)
    u, v = rng.random(n_new), rng.random(n_new)
    fold = u + v > 1.0
    u, v = np.where(fold, 1.0 - u, u), np.where(fold, 1.0 - v, v)
    a, b, c = verts[faces[tri, 0]], verts[faces[tri, 1]], verts[faces[tri, 2]]
    p = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    # radius: this level's scale, smaller the further from the cloud's centre; the distance is taken
    # per axis in units of the cloud's half extent and normalised by its largest value on this surface
    centre, half = _cloud_frame(balls)
    d_max = max(float(np.linalg.norm((centroids - centre) / half, axis=1).max()), 1e-12)
    dist = np.clip(np.linalg.norm((p - centre) / half, axis=1) / d_max, 0.0, 1.0)
    scale = float(base.radii.mean()) * cfg.radius_ratio**level
    radii = scale * (1.0 - cfg.radius_shrink * dist) * rng.uniform(1.0 - cfg.radius_jitter, 1.0 + cfg.radius_jitter, n_new)
    offset = rng.uniform(cfg.normal_offset - 0.25, cfg.normal_offset + 0.25, n_new)
    centres = p + normals[tri] * (offset * radii)[:, None]
    # flat base: with probability flat_bottom, a child whose own surface would reach below
    # base_height is lifted until it just touches it
    reach = iso_radius_fraction(min(cfg.iso_level, 0.99)) * radii
    lift = (rng.random(n_new) < cfg.flat_bottom) & (centres[:, 2] - reach < cfg.base_height)
    centres[lift, 2] = cfg.base_height + reach[lift]
    dens_scale = float(base.densities.mean()) * cfg.density_ratio**level
    dens = dens_scale * rng.uniform(1.0 - cfg.density_jitter, 1.0 + cfg.density_jitter, n_new)
    return Metaballs(centres, radii, dens)


def _grow_with_rng(base: Metaballs, cfg: GrowthConfig, rng: np.random.Generator, what: str) -> list[Metaballs]:
    if len(base) == 0:
        _fail("base balls", "at least one metaball", 0, "start from a cloud type or a non-empty Metaballs")
    counts: Sequence[int | None]
    if cfg.n_balls is not None:
        n_new = cfg.n_balls - len(base)
        if n_new < 0:
            _fail("n_balls", f"an integer >= {len(base)} (the {what} base balls)", cfg.n_balls,
                  f"pass n_balls >= {len(base)} or None for the default")
        if n_new > 0 and cfg.levels == 0:
            _fail("levels", f"at least 1 growth level to reach n_balls={cfg.n_balls} from {len(base)} base balls",
                  cfg.levels, f"pass levels >= 1 or n_balls={len(base)}")
        counts = _level_counts(n_new, cfg.levels, cfg.level_growth) if cfg.levels else []
    else:
        counts = [None] * cfg.levels
    out = [base]
    current = base
    for level, n in enumerate(counts, start=1):
        new = _spawn(current, base, level, n, cfg, rng)
        current = current.concat(new)
        out.append(current)
    return out


def grow(base: Metaballs, config: GrowthConfig | None = None, seed: int = 0) -> list[Metaballs]:
    """Grow from given base balls; returns the balls after each level (index 0 = ``base``)."""
    seed = _check_seed(seed)
    cfg = config or GrowthConfig()
    if not isinstance(base, Metaballs):
        _fail("base", "a Metaballs", type(base).__name__, "wrap arrays as Metaballs(centres, radii, densities)")
    return _grow_with_rng(base, cfg, np.random.default_rng(seed), "given")


# --------------------------------------------------------------------------------------------------
# Cloud types: base-ball generators and growth presets
# --------------------------------------------------------------------------------------------------

# The base balls' bottoms sit at base_height: a lone ball's isosurface (iso 0.1) has radius ~0.79 R.
_ISO_FRAC = 0.8


def _cumulus_base(rng: np.random.Generator, base: float) -> Metaballs:
    """Fair-weather cumulus: a row of 6 balls (R 0.30-0.42 km) ~1.5 km long topped by 3 (R 0.28-0.38 km)."""
    n_low, n_top = 6, 3
    x = np.linspace(-0.65, 0.65, n_low) + rng.uniform(-0.08, 0.08, n_low)
    y = rng.uniform(-0.3, 0.3, n_low)
    r = rng.uniform(0.30, 0.42, n_low)
    low = np.stack([x, y, base + _ISO_FRAC * r], 1)
    xt = rng.uniform(-0.4, 0.4, n_top)
    yt = rng.uniform(-0.2, 0.2, n_top)
    rt = rng.uniform(0.28, 0.38, n_top)
    top = np.stack([xt, yt, base + _ISO_FRAC * 0.36 + rng.uniform(0.30, 0.45, n_top)], 1)
    c = np.concatenate([low, top])
    rr = np.concatenate([r, rt])
    return Metaballs(c, rr, rng.uniform(0.9, 1.1, len(rr)))


def _layered_tower(rng: np.random.Generator, base: float, counts, ring, radius, dz, tilt: float) -> np.ndarray:
    """Ball centres and radii of a tower of horizontal rings: layer k has counts[k] balls of radius
    ~radius[k] on a ring of radius ring[k] (km), layers dz[k] apart, leaning ``tilt`` km per layer in +x.
    Returns (n, 4) rows (x, y, z, R)."""
    rows = []
    z = base + _ISO_FRAC * radius[0]
    for k, n in enumerate(counts):
        if k:
            z += dz[k - 1] * rng.uniform(0.9, 1.1)
        phase = rng.uniform(0, 2 * np.pi)
        ang = phase + 2 * np.pi * np.arange(n) / n + rng.uniform(-0.3, 0.3, n)
        rad = ring[k] * rng.uniform(0.7, 1.1, n) if n > 1 else np.abs(rng.normal(0.0, 0.1, 1))
        r = radius[k] * rng.uniform(0.85, 1.15, n)
        zz = z + rng.uniform(-0.1, 0.1, n) * radius[k]
        if k == 0:
            zz = base + _ISO_FRAC * r  # the lowest layer's isosurface touches the base
        rows.append(np.stack([tilt * k + rad * np.cos(ang), rad * np.sin(ang), zz, r], 1))
    return np.concatenate(rows)


def _towering_base(rng: np.random.Generator, base: float) -> Metaballs:
    """Towering cumulus (cumulus congestus): 15 balls in 5 rings (5, 4, 3, 2, 1 balls; ring radii
    0.9 -> 0 km; R ~0.52 -> 0.42 km) stacked 0.55 km apart: ~2.8 km wide, ~3 km tall."""
    t = _layered_tower(rng, base, counts=(5, 4, 3, 2, 1), ring=(0.9, 0.7, 0.55, 0.35, 0.0),
                       radius=(0.52, 0.52, 0.5, 0.46, 0.42), dz=(0.55, 0.55, 0.5, 0.45), tilt=0.05)
    return Metaballs(t[:, :3], t[:, 3], rng.uniform(0.9, 1.1, len(t)))


def _cumulonimbus_base(rng: np.random.Generator, base: float) -> Metaballs:
    """Cumulonimbus with anvil (incus): a 25-ball tower in 6 rings (ring radii 2.0 -> 1.1 km,
    R ~1.0 km) rising ~6 km, and a 19-ball anvil (R 0.85-1.15 km), a layer ~2 km thick spreading
    ~10 km along the wind (+x) and ~8 km across, whose edges droop slightly."""
    t = _layered_tower(rng, base, counts=(6, 5, 4, 4, 3, 3), ring=(2.0, 1.6, 1.4, 1.3, 1.2, 1.1),
                       radius=(1.0, 1.0, 0.95, 0.95, 0.9, 0.9), dz=(1.05, 1.05, 1.0, 1.0, 1.0), tilt=0.1)
    top = float(t[:, 2].max()) + 0.5
    # anvil: a centre ball and rings of 6 and 12 (1.6 km apart, so neighbours' fields join above the
    # iso level), stretched 1.3x and pushed 1.5 km downwind (+x), edges drooping
    ring_r = np.concatenate([[0.0], np.full(6, 1.6), np.full(12, 3.2)])
    phi = np.concatenate([[0.0], np.arange(6) * np.pi / 3, np.arange(12) * np.pi / 6]) + rng.uniform(-0.15, 0.15, 19)
    ring_r = ring_r * rng.uniform(0.9, 1.1, 19)
    ax = 1.5 + 1.3 * ring_r * np.cos(phi)
    ay = ring_r * np.sin(phi)
    az = top + rng.uniform(-0.2, 0.2, 19) - 0.12 * ring_r
    ra = rng.uniform(0.85, 1.15, 19)
    c = np.concatenate([t[:, :3], np.stack([ax, ay, az], 1)])
    rr = np.concatenate([t[:, 3], ra])
    return Metaballs(c, rr, rng.uniform(0.9, 1.1, len(rr)))


@dataclass(frozen=True)
class CloudType:
    """A preset: its base-ball generator ``generator(rng, base_height) -> Metaballs`` (a fixed number of
    balls, ``n_base``), its default total ball count and its growth parameters."""

    name: str
    description: str
    n_base: int
    n_balls: int
    generator: Callable[[np.random.Generator, float], Metaballs] = field(repr=False)
    growth: tuple[tuple[str, Any], ...] = ()

    def config(self, **overrides: Any) -> GrowthConfig:
        return GrowthConfig.from_dict({"n_balls": self.n_balls, **dict(self.growth), **overrides})


CLOUD_TYPES: dict[str, CloudType] = {
    "cumulus": CloudType(
        "cumulus", "fair-weather cumulus (cumulus humilis): ~1.5-2 km wide, ~1 km thick, flat base",
        9, 338, _cumulus_base,
        (("levels", 3), ("flat_bottom", 0.9), ("upward_bias", 1.0), ("mc_resolution", 64)),
    ),
    "towering_cumulus": CloudType(
        "towering_cumulus", "towering cumulus (cumulus congestus): ~3 km wide, ~3 km tall",
        15, 350, _towering_base,
        (("levels", 3), ("flat_bottom", 0.9), ("upward_bias", 2.0), ("mc_resolution", 80)),
    ),
    "cumulonimbus": CloudType(
        "cumulonimbus", "cumulonimbus with anvil (incus): ~8 km tall, anvil ~10 km across",
        44, 358, _cumulonimbus_base,
        (("levels", 3), ("flat_bottom", 0.9), ("upward_bias", 1.5), ("radius_ratio", 0.45), ("mc_resolution", 112)),
    ),
}


def cloud_type_names() -> list[str]:
    return list(CLOUD_TYPES)


def _resolve_type(cloud_type: Any) -> CloudType:
    if isinstance(cloud_type, CloudType):
        return cloud_type
    if isinstance(cloud_type, str) and cloud_type in CLOUD_TYPES:
        return CLOUD_TYPES[cloud_type]
    close = difflib.get_close_matches(str(cloud_type), list(CLOUD_TYPES), n=1) if isinstance(cloud_type, str) else []
    hint = f"did you mean {close[0]!r}?" if close else "pick one of the presets"
    _fail("cloud_type", "one of " + ", ".join(repr(k) for k in CLOUD_TYPES), cloud_type, hint)
    raise AssertionError  # unreachable


def base_balls(cloud_type: str | CloudType = "cumulus", seed: int = 0, base_height: float = 1.0) -> Metaballs:
    """The few large balls of a cloud type, the cloud's basic shape (level 0)."""
    seed = _check_seed(seed)
    ct = _resolve_type(cloud_type)
    cfg = ct.config(base_height=base_height)
    return _seat_on_base(ct.generator(np.random.default_rng(seed), cfg.base_height), cfg)


def _seat_on_base(balls: Metaballs, cfg: GrowthConfig) -> Metaballs:
    """Shift generated base balls vertically so the lowest point of their isosurface is at
    ``base_height`` (overlapping balls' fields add, so their surface reaches below a lone ball's)."""
    z_min = float(isosurface(balls, cfg.iso_level, cfg.mc_resolution)[0][:, 2].min())
    return Metaballs(balls.centres + np.array([0.0, 0.0, cfg.base_height - z_min]), balls.radii, balls.densities)


def grow_levels(cloud_type: str | CloudType | Metaballs = "cumulus", seed: int = 0, n_balls: int | None = None,
                config: GrowthConfig | None = None, **overrides: Any) -> list[Metaballs]:
    """The cloud after each growth level: ``[base balls, after level 1, ..., final]``.

    ``cloud_type`` is a preset name, a ``CloudType`` or base ``Metaballs``. ``n_balls`` (total count,
    base included) defaults to the preset's (338 cumulus, 350 towering cumulus, 358 cumulonimbus);
    ``overrides`` are ``GrowthConfig`` fields (unknown names are rejected). The same seed gives the
    same balls (one ``numpy.random.default_rng(seed)`` draws the base balls, then the growth)."""
    seed = _check_seed(seed)
    if n_balls is not None and (not _is_int(n_balls) or n_balls < 0):
        _fail("n_balls", "a non-negative integer (total balls, base included) or None", n_balls,
              "pass e.g. n_balls=350, or None for the preset's count")
    if isinstance(cloud_type, Metaballs):
        base_cfg = (config or GrowthConfig()).to_dict()
        if n_balls is not None:
            base_cfg["n_balls"] = n_balls
        cfg = GrowthConfig.from_dict({**base_cfg, **overrides})
        return _grow_with_rng(cloud_type, cfg, np.random.default_rng(seed), "given")
    ct = _resolve_type(cloud_type)
    if config is not None:
        cfg_dict = {**config.to_dict(), **overrides}
        if n_balls is not None:
            cfg_dict["n_balls"] = n_balls
        cfg = GrowthConfig.from_dict(cfg_dict)
    else:
        cfg = ct.config(**({"n_balls": n_balls} if n_balls is not None else {}), **overrides)
    rng = np.random.default_rng(seed)
    base = _seat_on_base(ct.generator(rng, cfg.base_height), cfg)
    return _grow_with_rng(base, cfg, rng, f"{ct.name!r}")


def grow_cloud(cloud_type: str | CloudType | Metaballs = "cumulus", seed: int = 0, n_balls: int | None = None,
               config: GrowthConfig | None = None, **overrides: Any) -> Metaballs:
    """Grow a fractal metaball cloud (paper section 4) and return its balls; see ``grow_levels``."""
    return grow_levels(cloud_type, seed, n_balls, config, **overrides)[-1]
