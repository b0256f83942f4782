"""Typed fit options (a dataclass that rejects unknown keys), from TOML, a dict or ``--set key=value``."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cloudfit.errors import CloudfitInputError

SOLVERS = ("adam", "lbfgs", "lm", "dogleg", "gauss_newton", "bfgs")
TORCH_SOLVERS = ("adam", "lbfgs")
JAX_SOLVERS = ("lm", "dogleg", "gauss_newton", "bfgs")
LOSS_MASKS = ("all", "cloud", "dilated")
MODELS = ("full", "single", "scene")
MS_METHODS = ("diffusion", "reference_pattern+diffusion", "discrete_ordinates", "auto")
DEFAULT_FREE_RENDER = ("centres", "radii", "densities", "g", "albedo")
# albedo is not in the photo default: with single scattering the image is linear in albedo x exposure
# gain, so with an unknown exposure the albedo is not identified (J^T J reports it as 'inf')
DEFAULT_FREE_PHOTO = ("centres", "radii", "densities", "g", "sun", "exposure", "white_balance")


def _meta(doc: str, **kw):
    return dict(doc=doc, **kw)


@dataclass
class FitOptions:
    """Every option of ``cloudfit fit`` (keys of an ``--options`` TOML file / ``--set``)."""

    solver: str = field(default="adam", metadata=_meta(
        "adam, lbfgs (torch); lm, dogleg, gauss_newton, bfgs (optimistix)", choices=SOLVERS))
    final_solver: str = field(default="auto", metadata=_meta(
        "solver of the last (full-size) stage; 'auto': lm after adam's coarse stages when the loss is a sum of squares and model "
        "is not full, else the same as solver", choices=("auto",) + SOLVERS))
    free: list | str = field(default="auto", metadata=_meta(
        "free parameter groups, or 'auto' (renders: centres, radii, densities, g, albedo; photos: centres, radii, densities, g, "
        "sun, exposure, white_balance)"))
    loss: dict = field(default_factory=lambda: {"l2": 1.0}, metadata=_meta(
        "loss terms and weights: l2, log_l2, l1, log_l1, ssim, ms_ssim"))
    loss_mask: str = field(default="all", metadata=_meta(
        "pixels in the loss: all, cloud, dilated (cloud mask grown by 5 %)", choices=LOSS_MASKS))
    log_eps: float = field(default=0.02, metadata=_meta("log losses use ln(x + log_eps * mean(target))", min=0.0))
    levels: int = field(default=2, metadata=_meta(
        "coarse pyramid levels before the full-size one (0 = no pyramid)", min=0, max=5))
    iters: list = field(default_factory=lambda: [150, 200, 50], metadata=_meta(
        "iterations per stage, coarse to fine (levels + 1 entries)"))
    lr: float = field(default=0.05, metadata=_meta(
        "Adam learning rate on the unconstrained variables", min=0.0, min_exclusive=True))
    lr_decay: float = field(default=0.1, metadata=_meta(
        "Adam: learning rate at a stage's end / at its start", min=0.0, max=1.0, min_exclusive=True))
    lbfgs_history: int = field(default=20, metadata=_meta("L-BFGS memory", min=1))
    rtol: float = field(default=1e-6, metadata=_meta("optimistix solvers' relative tolerance", min=0.0))
    atol: float = field(default=1e-9, metadata=_meta("optimistix solvers' absolute tolerance", min=0.0))
    grid_resolution: int | None = field(default=None, metadata=_meta(
        "voxels along the longest axis at full size (default: the scene's density.resolution, 64 for photos)", min=8, max=512))
    dtype: str = field(default="float32", metadata=_meta("render precision", choices=("float32", "float64")))
    max_balls: int = field(default=24, metadata=_meta("most balls of the initial packing and of growth", min=1, max=512))
    init_coverage: float = field(default=0.97, metadata=_meta(
        "initial packing stops at this fraction of cloud pixels covered", min=0.0, max=1.0))
    min_radius_px: float = field(default=1.5, metadata=_meta("smallest initial ball radius in pixels", min=0.0))
    model: str = field(default="full", metadata=_meta(
        "forward model of the fit: full = orders >= 2 by ms_method and sky light on the cloud from sky_elements elements (the "
        "default); single = single scattering only (fast preview, biased: the missing orders are absorbed into g); scene = the "
        "render settings of the target's scene file (photos: as full)", choices=MODELS))
    ms_method: str = field(default="diffusion", metadata=_meta(
        "model = full: how orders >= 2 are computed (diffusion: fast; discrete_ordinates: converging, 5-10x the cost per "
        "iteration, see docs/multiple-scattering.md)", choices=MS_METHODS))
    final_ms_method: str = field(default="discrete_ordinates", metadata=_meta(
        "model = full: orders >= 2 of the last (full-size) stage and of the uncertainties: discrete_ordinates (default; "
        "coarse-to-fine in angular resolution: the cheap diffusion for the coarse stages, the converging solve at full size; on "
        "the Mitsuba acceptance set it cut the mean bias from -0.4..-29 % to -0.3..-10 % and raised the 2-sigma coverage of tau "
        "and g from 62 % to 75 %) or same (as ms_method)", choices=("same",) + MS_METHODS))
    ordinates_n: int = field(default=2, metadata=_meta(
        "discrete ordinates in a fit: angular resolution n (2 n^2 directions)", min=2, max=16))
    sky_elements: int = field(default=6, metadata=_meta(
        "model = full: sky elements lighting the cloud (0 = no sky light on the cloud; photos use the photo's median sky colour)",
        choices=(0, 6, 14, 18, 26)))
    priors: bool = field(default=True, metadata=_meta(
        "physical priors on g, albedo and exposure (below) and the sun above the horizon; false = the image alone (a parameter "
        "it cannot determine is then reported as such)"))
    prior_g: list = field(default_factory=lambda: [0.85, 0.05], metadata=_meta(
        "[mean, sigma] of the Gaussian prior on g: water-droplet clouds in visible light have a Mie mean cosine of 0.84-0.87"))
    prior_albedo: list = field(default_factory=lambda: [-3.5, 0.75], metadata=_meta(
        "[mean, sigma] of the Gaussian prior on log10(1 - albedo): water clouds in visible light, "
        "albedo 0.99-0.99999 at 2 sigma"))
    model_error: float = field(default=0.0, metadata=_meta(
        "renders with priors: the forward model's relative brightness error; > 0 frees the render's gain as a nuisance with "
        "prior N(0, log2(1 + model_error)) stops, which absorbs the model's brightness error instead of g and the density "
        "(measured on the Mitsuba acceptance set with 0.15: no better coverage than 0, so off by default)", min=0.0, max=1.0))
    prior_exposure_sigma: float = field(default=2.0, metadata=_meta(
        "photos: sigma (stops) of the prior on the exposure around its initial least-squares estimate (0 = none)", min=0.0))
    sun_above_horizon: bool = field(default=True, metadata=_meta(
        "with priors: a fitted sun stays 0.5-89.5 deg above the horizon"))
    g_init: float | None = field(default=None, metadata=_meta(
        "initial asymmetry g (default: the prior's mean with priors, else 0.7)", min=-0.98, max=0.98))
    optics_in_coarse_stages: bool = field(default=False, metadata=_meta(
        "fit g and albedo in the coarse stages too (default: held at their initial values until the full-size stage, where the "
        "image's noise is measured; in the coarse stages the shape misfit is model error that g absorbed: a Mitsuba target's g "
        "went from 0.84 to 0.73)"))
    albedo_init: float = field(default=0.999, metadata=_meta("initial albedo", min=0.01, max=0.99999))
    albedo_min: float = field(default=0.9, metadata=_meta(
        "lower bound of a fitted albedo (water clouds in visible light: 0.99-0.99999; with single scattering the albedo trades "
        "off against g, and unbounded fits drifted to 0.7-0.8)", min=0.0, max=0.999))
    depth_km: float | None = field(default=None, metadata=_meta(
        "initial ball depth (default: camera to look_at; photos: photo_distance_km)", min=0.0, min_exclusive=True))
    prune: bool = field(default=True, metadata=_meta("remove balls the image does not need"))
    prune_tol: float = field(default=0.002, metadata=_meta(
        "a ball is removed when removing it raises the loss by less than this fraction", min=0.0))
    grow: bool = field(default=True, metadata=_meta("add balls where the cloud is under-covered"))
    grow_max: int = field(default=4, metadata=_meta("most balls added per structure round", min=0))
    grow_min_px: float = field(default=2.0, metadata=_meta(
        "a new ball needs an under-covered disc of at least this radius (px)", min=0.5))
    grow_residual: float = field(default=0.15, metadata=_meta(
        "also grow where the local |luminance error| exceeds this x the median cloud luminance (0 = off)", min=0.0))
    reg_weight: float = field(default=1e-9, metadata=_meta("ridge weight on the unconstrained vector's change", min=0.0))
    checkpoint_every: int = field(default=10, metadata=_meta(
        "checkpoint every this many iterations (0 = only at stage ends)", min=0))
    time_limit_s: float = field(default=900.0, metadata=_meta(
        "stop (status 'time limit') after this many seconds (default 15 min; 0 = no limit)", min=0.0))
    divergence_factor: float = field(default=1e3, metadata=_meta(
        "'diverged' when the loss exceeds this times the stage's initial loss", min=1.0))
    poor_fit_rmse: float = field(default=0.5, metadata=_meta(
        "end with status 'poor_fit' when the cloud pixels' relative RMSE stays above this (0 = off)", min=0.0))
    uncertainty: bool = field(default=True, metadata=_meta(
        "compute uncertainties at the optimum (Laplace posterior with the residuals' block-correlated noise; "
        "see docs/fitting.md)"))
    uncertainty_params: str = field(default="global", metadata=_meta(
        "global: over the scene-wide parameters (g, albedo, exposure, sun, ..., a common density scale and a common size scale "
        "of the balls; the balls' shapes held): a few Jacobian columns; "
        "all: over every free parameter (one Jacobian column each)", choices=("global", "all")))
    noise_block_px: int = field(default=8, metadata=_meta(
        "side (pixels, full size) of the residual blocks over which the fit's noise is taken as correlated", min=1, max=256))
    photo_fov_deg: float = field(default=45.0, metadata=_meta(
        "photos: vertical field of view of the default camera", min=1.0, max=170.0))
    photo_pitch_deg: float = field(default=20.0, metadata=_meta("photos: camera pitch above the horizon", min=-89.0, max=89.0))
    photo_distance_km: float = field(default=5.0, metadata=_meta("photos: distance to the cloud", min=0.0, min_exclusive=True))
    photo_extinction: float = field(default=30.0, metadata=_meta(
        "photos: extinction per unit density (km^-1)", min=0.0, min_exclusive=True))
    max_size: int = field(default=128, metadata=_meta(
        "photos are downsampled to at most this many pixels on the longer edge", min=8, max=4096))
    seed: int = field(default=0, metadata=_meta("random seed"))

    def __post_init__(self) -> None:
        self.validate()

    # -- validation ---------------------------------------------------------------------------
    def validate(self, file: str | None = None) -> "FitOptions":
        from cloudfit.fit.losses import LOSS_TERMS, LSQ_TERMS
        from cloudfit.fit.params import GROUPS

        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            m = f.metadata
            if v is None:
                if f.default is not None or f.default_factory is not dataclasses.MISSING:
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{f.name}", expected="a value", got=None)
                continue
            if "choices" in m and v not in m["choices"]:
                raise CloudfitInputError("invalid value", file=file, key=f"fit.{f.name}",
                                         expected="one of " + ", ".join(map(str, m["choices"])), got=v)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if not math.isfinite(v):
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{f.name}", expected="a finite number", got=v)
                lo, hi = m.get("min"), m.get("max")
                if lo is not None and (v < lo or (m.get("min_exclusive") and v == lo)):
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{f.name}",
                                             expected=f"{'>' if m.get('min_exclusive') else '>='} {lo}", got=v)
                if hi is not None and v > hi:
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{f.name}", expected=f"<= {hi}", got=v)
        if self.free != "auto":
            if not isinstance(self.free, (list, tuple)) or not self.free:
                raise CloudfitInputError("invalid value", file=file, key="fit.free",
                                         expected="'auto' or a non-empty list of " + ", ".join(GROUPS), got=self.free)
            bad = [g for g in self.free if g not in GROUPS]
            if bad:
                raise CloudfitInputError("unknown parameter group", file=file, key="fit.free",
                                         expected="any of " + ", ".join(GROUPS), got=bad)
        if not isinstance(self.loss, dict) or not self.loss:
            raise CloudfitInputError("invalid value", file=file, key="fit.loss", expected="a table of term = weight",
                                     got=self.loss)
        for k, w in self.loss.items():
            if k not in LOSS_TERMS:
                raise CloudfitInputError("unknown loss term", file=file, key=f"fit.loss.{k}",
                                         expected="one of " + ", ".join(LOSS_TERMS), got=k)
            if not isinstance(w, (int, float)) or isinstance(w, bool) or not w >= 0:
                raise CloudfitInputError("invalid loss weight", file=file, key=f"fit.loss.{k}", expected="a number >= 0", got=w)
        if (self.solver in ("lm", "dogleg", "gauss_newton") or self.final_solver in ("lm", "dogleg", "gauss_newton")) and \
                not all(k in LSQ_TERMS for k, w in self.loss.items() if w):
            raise CloudfitInputError("least-squares solvers need a sum-of-squares loss", file=file, key="fit.loss",
                                     expected="only l2 / log_l2 with solver " + str(self.final_solver or self.solver),
                                     got=self.loss,
                                     fix="use solver adam, lbfgs or bfgs for l1/ssim/ms_ssim")
        for key in ("prior_g", "prior_albedo"):
            v = getattr(self, key)
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                         and math.isfinite(x) for x in v) and v[1] > 0):
                raise CloudfitInputError("invalid value", file=file, key=f"fit.{key}",
                                         expected="[mean, sigma] with sigma > 0", got=v)
        if not -0.98 <= self.prior_g[0] <= 0.98:
            raise CloudfitInputError("invalid value", file=file, key="fit.prior_g", expected="a mean in [-0.98, 0.98]",
                                     got=self.prior_g)
        if not self.prior_albedo[0] < 0:
            raise CloudfitInputError("invalid value", file=file, key="fit.prior_albedo",
                                     expected="a mean of log10(1 - albedo) below 0", got=self.prior_albedo)
        if not isinstance(self.iters, (list, tuple)) or len(self.iters) != self.levels + 1 or \
                not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in self.iters):
            raise CloudfitInputError("invalid value", file=file, key="fit.iters",
                                     expected=f"a list of {self.levels + 1} non-negative integers (levels + 1)", got=self.iters)
        return self

    # -- construction -------------------------------------------------------------------------
    @staticmethod
    def from_dict(data: dict[str, Any], file: str | None = None, base: "FitOptions | None" = None) -> "FitOptions":
        if "fit" in data and isinstance(data["fit"], dict) and len(data) == 1:
            data = data["fit"]
        known = {f.name: f for f in dataclasses.fields(FitOptions)}
        for k in data:
            if k not in known:
                raise CloudfitInputError("unknown fit option", file=file, key=f"fit.{k}",
                                         fix="known options: " + ", ".join(sorted(known)))
        values = dataclasses.asdict(base) if base is not None else {}
        values.update(data)
        # type coercion: ints given as floats are rejected, floats given as ints accepted
        for k, v in list(values.items()):
            f = known[k]
            if isinstance(f.default, float) or f.type in ("float", "float | None"):
                if isinstance(v, int) and not isinstance(v, bool):
                    values[k] = float(v)
                elif v is not None and not isinstance(v, float):
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{k}", expected="a number", got=v)
            elif f.type in ("int", "int | None"):
                if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
                    raise CloudfitInputError("invalid value", file=file, key=f"fit.{k}", expected="an integer", got=v)
            elif f.type == "bool" and not isinstance(v, bool):
                raise CloudfitInputError("invalid value", file=file, key=f"fit.{k}", expected="true or false", got=v)
            elif f.type == "str" and not isinstance(v, str):
                raise CloudfitInputError("invalid value", file=file, key=f"fit.{k}", expected="a string", got=v)
        opts = FitOptions.__new__(FitOptions)
        for k, f in known.items():
            if k in values:
                setattr(opts, k, values[k])
            else:
                setattr(opts, k, f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
        return opts.validate(file)

    @staticmethod
    def from_toml(path: str | Path, base: "FitOptions | None" = None) -> "FitOptions":
        p = Path(path)
        if not p.is_file():
            raise CloudfitInputError("options file not found", file=str(p))
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except UnicodeDecodeError:
            raise CloudfitInputError("not a UTF-8 text file (a TOML file was expected)", file=str(p),
                                     fix="pass the options TOML here, not an image") from None
        except tomllib.TOMLDecodeError as exc:
            raise CloudfitInputError(f"not valid TOML ({exc})", file=str(p)) from None
        return FitOptions.from_dict(data, file=str(p), base=base)

    def with_overrides(self, items: list[str] | None) -> "FitOptions":
        """``key=value`` strings (value in TOML syntax; bare words are strings)."""
        if not items:
            return self
        from cloudfit.config import parse_set

        data: dict[str, Any] = {}
        for text in items:
            parts, parsed = parse_set(text, dotted=False)
            if parts[0] == "fit" and len(parts) > 1:
                parts = parts[1:]
            k = ".".join(parts)
            if len(parts) > 1:  # loss.l2=1
                head, sub = parts[0], ".".join(parts[1:])
                data.setdefault(head, dict(getattr(self, head) if isinstance(getattr(self, head, None), dict) else {}))
                data[head][sub] = parsed
            else:
                data[k] = parsed
        return FitOptions.from_dict(data, base=self)

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def stage_solver(self, last: bool) -> str:
        """The solver of a stage (``last``: the full-size one)."""
        from cloudfit.fit.losses import LSQ_TERMS

        if not last:
            return self.solver
        if self.final_solver != "auto":
            return self.final_solver
        lsq = all(k in LSQ_TERMS for k, w in self.loss.items() if w)
        # LM needs the full Jacobian (one JVP per parameter) every step: affordable with single
        # scattering (~7 s per step at 80^2), not with the full model (~21 s per step)
        return "lm" if (self.solver == "adam" and lsq and self.levels > 0 and self.model != "full") else self.solver

    def initial_g(self) -> float:
        if self.g_init is not None:
            return float(self.g_init)
        return float(self.prior_g[0]) if self.priors else 0.7

    def free_groups(self, kind: str) -> tuple[str, ...]:
        if self.free == "auto":
            if kind == "photo":
                return DEFAULT_FREE_PHOTO
            # a render's exposure is known; with a model error its gain is a nuisance with that prior
            return DEFAULT_FREE_RENDER + (("exposure",) if (self.priors and self.model_error > 0) else ())
        return tuple(self.free)


def options_markdown() -> str:
    """Table of the options for docs/fitting.md."""
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(FitOptions):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        rows.append(f"| `{f.name}` | `{default!r}` | {f.metadata.get('doc', '')} |")
    return "\n".join(rows)
