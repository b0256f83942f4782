"""Typed fit options (a ``cloudfit.config.Schema``: unknown keys rejected, every value checked), from
TOML, a dict or ``--set key=value``. docs/fitting.md's option table is generated from the fields
(``python -m cloudfit.config_docs``)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, get_args

from pydantic import Field, field_validator, model_validator

from cloudfit.config import Schema, fail, key
from cloudfit.errors import CloudfitInputError

Solver = Literal["adam", "lbfgs", "lm", "dogleg", "gauss_newton", "bfgs"]
MsMethod = Literal["diffusion", "reference_pattern+diffusion", "discrete_ordinates", "auto"]
SOLVERS: tuple[str, ...] = get_args(Solver)
TORCH_SOLVERS = ("adam", "lbfgs")
JAX_SOLVERS = ("lm", "dogleg", "gauss_newton", "bfgs")
LOSS_MASKS = ("all", "cloud", "dilated")
MODELS = ("full", "single", "scene")
MS_METHODS: tuple[str, ...] = get_args(MsMethod)
LSQ_SOLVERS = ("lm", "dogleg", "gauss_newton")
DEFAULT_FREE_RENDER = ("centres", "radii", "densities", "g", "albedo")
# albedo is not in the photo default: with single scattering the image is linear in albedo x exposure
# gain, so with an unknown exposure the albedo is not identified (J^T J reports it as 'inf')
DEFAULT_FREE_PHOTO = ("centres", "radii", "densities", "g", "sun", "exposure", "white_balance")
#: ``max_balls`` defaults: a render's cloud and a photo's (three of the five shared photos' fits
#: reached 24 at 12-22 % cloud RMSE; 48 measured in docs/fitting.md, "Photos").
RENDER_MAX_BALLS = 24
PHOTO_MAX_BALLS = 48
#: ``detail_balls`` default for photos (renders: 0): the fractal-detail round's children
PHOTO_DETAIL_BALLS = 48
#: ``texture_iters`` default for photos (renders: 0): the voxel texture round's Adam iterations
#: (40 in the first photo run, where the cloud RMSE was still falling at the 40th on N031 and N083)
PHOTO_TEXTURE_ITERS = 100

Weight = Annotated[float, Field(ge=0.0)]
Count = Annotated[int, Field(ge=0)]
MeanSigma = Annotated[list[float], Field(min_length=2, max_length=2)]


class FitOptions(Schema):
    """Every option of ``cloudfit fit`` (keys of an ``--options`` TOML file / ``--set``)."""

    section: ClassVar[str] = "fit"
    unknown_message: ClassVar[str] = "unknown fit option"

    solver: Solver = key("adam", "adam, lbfgs (torch); lm, dogleg, gauss_newton, bfgs (optimistix)")
    final_solver: Literal["auto", Solver] = key("auto", (
        "solver of the last (full-size) stage; 'auto': lm after adam's coarse stages when the loss is a sum of squares and model "
        "is not full, else the same as solver"))
    free: str | list[str] = key("auto", (
        "free parameter groups, or 'auto' (renders: centres, radii, densities, g, albedo; photos: centres, radii, densities, g, "
        "sun, exposure, white_balance)"))
    loss: dict[str, Weight] = key({"l2": 1.0}, "loss terms and weights: l2, log_l2, l1, log_l1, ssim, ms_ssim")
    loss_mask: Literal["all", "cloud", "dilated"] = key("all", (
        "pixels in the loss: all, cloud, dilated (cloud mask grown by 5 %)"))
    log_eps: float = key(0.02, "log losses use ln(x + log_eps * mean(target))", ge=0.0)
    levels: int = key(2, "coarse pyramid levels before the full-size one (0 = no pyramid)", ge=0, le=5)
    iters: list[Count] = key([150, 200, 50], "iterations per stage, coarse to fine (levels + 1 entries)")
    lr: float = key(0.05, "Adam learning rate on the unconstrained variables", gt=0.0)
    lr_decay: float = key(0.1, "Adam: learning rate at a stage's end / at its start", gt=0.0, le=1.0)
    lbfgs_history: int = key(20, "L-BFGS memory", ge=1)
    rtol: float = key(1e-6, "optimistix solvers' relative tolerance", ge=0.0)
    atol: float = key(1e-9, "optimistix solvers' absolute tolerance", ge=0.0)
    grid_resolution: int | None = key(None, (
        "voxels along the longest axis at full size (default: the scene's density.resolution, 64 for photos)"), ge=8, le=512)
    dtype: Literal["float32", "float64"] = key("float32", "render precision")
    max_balls: int | None = key(None, (
        "most balls of the initial packing and of growth (default: 24 for renders, 48 for photos: with 24 three of the five "
        "shared photos' fits reached the cap at 12-22 % cloud RMSE, docs/fitting.md)"), ge=1, le=512)
    init_thickness_starts: list[Annotated[float, Field(gt=0.0)]] = key([3.0], (
        "density scales of the initial balls (x the density their cloud-mask alpha implies): the first stage runs from each, "
        "the fit goes on from the one with the lowest first-stage image loss (against the thin-cloud local minimum of one "
        "view of a thick cloud), and balls grown later get the chosen scale too; the default [3.0]: on the Mitsuba "
        "acceptance set it raised the optical thickness's 2-sigma coverage from 38 to 62 % against [1.0] (the multi-start "
        "[1, 3] chose x 3 on 2 of 8 and left it at 38 %), see docs/fitting.md"), min_length=1, max_length=6)
    init_coverage: float = key(0.97, "initial packing stops at this fraction of cloud pixels covered", ge=0.0, le=1.0)
    min_radius_px: float = key(1.5, "smallest initial ball radius in pixels", unit="px", ge=0.0)
    init_views: Literal["auto", "hull", "first"] = key("auto", (
        "initial balls with several views: hull = a sphere packing of the views' visual hull (cloudfit.fit.hull_init; "
        "the amount of cloud of view 0's disc packing), first = view 0's disc packing at one depth (a flat sheet facing "
        "view 0); auto = hull with two or more views (with one view every choice is view 0's disc packing)"))
    model: Literal["full", "single", "scene"] = key("full", (
        "forward model of the fit: full = orders >= 2 by ms_method and sky light on the cloud from sky_elements elements (the "
        "default); single = single scattering only (fast preview, biased: the missing orders are absorbed into g); scene = the "
        "render settings of the target's scene file (photos: as full)"))
    ms_method: MsMethod = key("discrete_ordinates", (
        "model = full: how orders >= 2 are computed in every stage (discrete_ordinates: the converging solve at ordinates_n, "
        "with the sky light through the same solve, the default; diffusion: 2-3x cheaper per iteration but another model "
        "than the last stage's: with diffusion in the coarse stages and the ordinates at full size the photo fits were "
        "0.7-6.8 points worse, see docs/fitting.md)"))
    final_ms_method: Literal["same", MsMethod] = key("same", (
        "model = full: orders >= 2 of the last (full-size) stage and of the uncertainties: same (as ms_method, the "
        "default), a method (e.g. diffusion coarse stages with discrete_ordinates at full size, the default before "
        "2026-12-21), or auto (chosen once, at the start of the last stage, by forward/auto.py for the tolerance below; "
        "the choice is in the report's info.final_ms_choice)"))
    tolerance: float = key(0.05, (
        "final_ms_method = auto: the relative RMSE per cloud pixel that the last stage's method must meet by its own estimate"),
        gt=0.0, lt=1.0)
    ordinates_n: int = key(2, "discrete ordinates in a fit: angular resolution n (2 n^2 directions)", ge=2, le=16)
    final_ordinates_n: int | None = key(None, (
        "model = full: the discrete ordinates' n in the last (full-size) stage and the uncertainties (default: "
        "ordinates_n for one or two views, at least 4 for three or more: there n = 2 ranks a thin low-g cloud above the "
        "truth)"), ge=2, le=16)
    sky_elements: Literal[0, 6, 14, 18, 26] = key(6, (
        "model = full: sky elements lighting the cloud (0 = no sky light on the cloud; photos use the photo's median sky "
        "colour)"))
    priors: bool = key(True, (
        "physical priors on g, albedo and exposure (below) and the sun above the horizon; false = the image alone (a parameter "
        "it cannot determine is then reported as such)"))
    prior_g: MeanSigma = key([0.85, 0.05], (
        "[mean, sigma] of the Gaussian prior on g: water-droplet clouds in visible light have a Mie mean cosine of 0.84-0.87"))
    prior_albedo: MeanSigma = key([-3.5, 0.75], (
        "[mean, sigma] of the Gaussian prior on log10(1 - albedo): water clouds in visible light, albedo 0.99-0.99999 at 2 "
        "sigma"))
    model_error: float = key(0.0, (
        "renders with priors: the forward model's relative brightness error; > 0 frees the render's gain as a nuisance with "
        "prior N(0, log2(1 + model_error)) stops, which absorbs the model's brightness error instead of g and the density "
        "(measured on the Mitsuba acceptance set with 0.15: no better coverage than 0, so off by default)"), ge=0.0, le=1.0)
    prior_photo_optical_thickness: list[float] = key([1.3, 0.0], (
        "photos: [mean, sigma] of a Gaussian prior on log10 of the cloud's optical thickness (the balls' area-weighted "
        "geometric mean through their centres); sigma 0 = none (the default). [1.3, 0.4] (tau 20, 3-130 at 2 sigma: cumulus) "
        "measured on the shared photos: tau up 10-25 %, cloud RMSE 0.5-0.9 points worse (docs/fitting.md, Photos)"),
        min_length=2, max_length=2)
    prior_exposure_sigma: float = key(2.0, (
        "photos: sigma of the prior on the exposure around its initial least-squares estimate (0 = none)"), unit="stops", ge=0.0)
    sun_above_horizon: bool = key(True, "with priors: a fitted sun stays 0.5-89.5 deg above the horizon")
    g_init: float | None = key(None, "initial asymmetry g (default: the prior's mean with priors, else 0.7)", ge=-0.98, le=0.98)
    optics_in_coarse_stages: bool = key(False, (
        "fit g and albedo in the coarse stages too (default: held at their initial values until the full-size stage, where the "
        "image's noise is measured; in the coarse stages the shape misfit is model error that g absorbed: a Mitsuba target's g "
        "went from 0.84 to 0.73)"))
    hold_g_below_information: float = key(0.5, (
        "with a g prior: at the full-size stage's start the Laplace posterior (g, albedo, extinction, exposure, density "
        "and size scales) measures how much of g the image determines, and again at the stage's end if g stayed free; "
        "below this information fraction g is held at the prior's mean in that stage (run again from its start where the "
        "end's check says so): the image cannot place such a g, and letting it move along the tau (1 - g) valley turned "
        "model error into g 0.65-0.76 and optical thicknesses 0.3-0.6x on Mitsuba targets; the report gives its "
        "prior-width posterior. 0 = g always free"),
        ge=0.0, le=1.0)
    albedo_init: float = key(0.999, "initial albedo", ge=0.01, le=0.99999)
    albedo_min: float = key(0.9, (
        "lower bound of a fitted albedo (water clouds in visible light: 0.99-0.99999; with single scattering the albedo trades "
        "off against g, and unbounded fits drifted to 0.7-0.8)"), ge=0.0, le=0.999)
    depth_km: float | None = key(None, "initial ball depth (default: camera to look_at; photos: photo_distance_km)", unit="km",
                                 gt=0.0)
    prune: bool = key(True, "remove balls the image does not need")
    prune_tol: float = key(0.002, "a ball is removed when removing it raises the loss by less than this fraction", ge=0.0)
    grow: bool = key(True, "add balls where the cloud is under-covered")
    grow_max: int = key(4, "most balls added per structure round", ge=0)
    grow_min_px: float = key(2.0, "a new ball needs an under-covered disc of at least this radius", unit="px", ge=0.5)
    grow_residual: float = key(0.15, (
        "also grow where the local |luminance error| exceeds this x the median cloud luminance (0 = off)"), ge=0.0)
    final_structure_rounds: int = key(0, (
        "after the full-size stage, this many more prune/grow rounds at full size, each followed by the full-size stage again "
        "from where it ended (only where the round changed the balls); the pass with the lowest image loss is the result. "
        "The coarse stages' rounds see the cloud at 1/2 and 1/4 size"), ge=0, le=8)
    detail_balls: int | None = key(None, (
        "after the full-size stage (and its final_structure_rounds), grow this many child balls by the paper's fractal "
        "process on the fitted cloud's surface (cloudfit.modelling.grow, one level; not counted against max_balls) and run "
        "the full-size stage once more with them free, where the time limit leaves room; kept only where that pass lowers "
        "the image loss (0 = off; default: 48 for photos, where it lowered the cloud RMSE on the four shared cumulus "
        "photos it ran on by 0.4-1.3 points, on Cu-N017 0.2 points more than 50 more iterations without children "
        "gave, docs/fitting.md; 0 for renders)"), ge=0, le=512)
    detail_radius_ratio: float = key(0.35, "detail_balls: child radius / the fitted balls' mean radius", gt=0.0, le=1.0)
    detail_density_ratio: float = key(0.5, "detail_balls: child centre density / the fitted balls' mean density", gt=0.0,
                                      le=2.0)
    texture_iters: int | None = key(None, (
        "after the fit (and its uncertainties), free one density per voxel of the fitted cloud's grid and fit the images' "
        "fine texture with this many Adam iterations (cloudfit.fit.texture; the reported parameters stay the metaball fit's, "
        "the image, the metrics and fitted_density.npz are the textured cloud's; 0 = off; default: 100 for photos (most "
        "stop at texture_time_limit_s), 0 for renders)"), ge=0, le=10000)
    texture_time_limit_s: float = key(300.0, (
        "the texture round stops when one more iteration would pass this many seconds of it (its own budget, beside "
        "time_limit_s; 0 = no limit)"), unit="s", ge=0.0)
    texture_lr: float = key(0.1, "texture round: Adam step in the voxels' softplus-inverse density", gt=0.0, le=10.0)
    texture_smooth: float = key(1e-3, (
        "texture round: weight of the smoothness prior (mean squared neighbour difference of the voxels' softplus-inverse "
        "density) beside the image loss"), ge=0.0)
    reg_weight: float = key(1e-9, "ridge weight on the unconstrained vector's change", ge=0.0)
    checkpoint_every: int = key(10, "checkpoint every this many iterations (0 = only at stage ends)", ge=0)
    time_limit_s: float = key(900.0, "stop (status 'time limit') after this many seconds (default 15 min; 0 = no limit)",
                              unit="s", ge=0.0)
    divergence_factor: float = key(1e3, "'diverged' when the loss exceeds this times the stage's initial loss", ge=1.0)
    poor_fit_rmse: float = key(0.5, (
        "end with status 'poor_fit' when the cloud pixels' relative RMSE stays above this (0 = off)"), ge=0.0)
    uncertainty: bool = key(True, (
        "compute uncertainties at the optimum (Laplace posterior with the residuals' block-correlated noise; see "
        "docs/fitting.md)"))
    uncertainty_params: Literal["global", "all"] = key("global", (
        "global: over the scene-wide parameters (g, albedo, exposure, sun, ..., a common density scale and a common size scale "
        "of the balls; the balls' shapes held): a few Jacobian columns; all: over every free parameter (one Jacobian column "
        "each)"))
    uncertainty_ordinates_tol: float = key(1e-7, (
        "GMRES relative residual of the discrete-ordinates solves while the uncertainties' Jacobian is taken (their "
        "double-vjp JVPs are exact only to it; below 1e-5 the solve runs in float64)"), gt=0.0, lt=1.0)
    uncertainty_model_check_n: int = key(6, (
        "angular resolution of the model-error check: at the optimum the image is rendered once more by discrete ordinates "
        "at this n (sun and sky through the solve), and each reported quantity's linearised move to that model is added "
        "to its sigma in quadrature (0 = off; skipped where the fit's model is already ordinates at this n or above on the "
        "check's grid, and for model = scene)"),
        ge=0, le=16)
    uncertainty_model_check_grid: int = key(2, (
        "the model-error check's multiple-scattering grid is this many times finer than the fit's (render.ms_downsample "
        "// this, at least 1: the density's own grid; 1 = the fit's grid; at ms_downsample 1 and n = 6 a render cost about "
        "10x the fit's n = 4 one on the fit's grid on the three-view clouds, once per view at the end): on the "
        "three-view Mitsuba targets the solve's grid, not its angular resolution, was the model's main error "
        "(docs/multiple-scattering.md)"), ge=1, le=8)
    noise_block_px: int = key(8, (
        "side (full size) of the residual blocks over which the fit's noise is taken as correlated"), unit="px", ge=1, le=256)
    photo_fov_deg: float = key(45.0, "photos: vertical field of view of the default camera", unit="deg", ge=1.0, le=170.0)
    photo_pitch_deg: float = key(20.0, "photos: camera pitch above the horizon", unit="deg", ge=-89.0, le=89.0)
    photo_distance_km: float = key(5.0, "photos: distance to the cloud", unit="km", gt=0.0)
    photo_extinction: float = key(30.0, "photos: extinction per unit density", unit="km^-1", gt=0.0)
    photo_time: str = key("", (
        "photos: when the photo was taken, ISO 8601 with its UTC offset (2024-06-21T14:30:00+02:00, or ...Z); with "
        "photo_latitude_deg and photo_longitude_deg the sun's elevation is computed (cloudfit.solar) and held, not fitted "
        "('' = unknown, or from the photo's EXIF with photo_metadata)"))
    photo_latitude_deg: float | None = key(None, "photos: where the photo was taken, north positive", unit="deg",
                                           ge=-90.0, le=90.0)
    photo_longitude_deg: float | None = key(None, "photos: where the photo was taken, east positive", unit="deg",
                                            ge=-180.0, le=360.0)
    photo_heading_deg: float | None = key(None, (
        "photos: compass direction of the view (clockwise from north); with time and place the sun's azimuth relative "
        "to the camera is held too (the whole sun is then fixed)"), unit="deg", ge=-360.0, le=360.0)
    photo_metadata: bool = key(True, (
        "photos: take the time (DateTimeOriginal + OffsetTimeOriginal), place (GPS) and heading (GPSImgDirection, true "
        "north) from the photo's EXIF where the photo_* options leave them unset"))
    max_size: int = key(128, (
        "photos larger than this are area-downsampled (exact box filter) to this many pixels on the longer edge"),
        unit="px", ge=8, le=4096)
    seed: int = key(0, "random seed")

    # -- validation ---------------------------------------------------------------------------
    @field_validator("free", mode="plain", json_schema_input_type=str | list[str])
    @classmethod
    def _free(cls, value: Any) -> str | list[str]:
        from cloudfit.fit.params import GROUPS

        if value == "auto":
            return value
        if not isinstance(value, (list, tuple)) or not value or not all(isinstance(g, str) for g in value):
            raise fail("invalid value", expected="'auto' or a non-empty list of " + ", ".join(GROUPS), got=value)
        bad = [g for g in value if g not in GROUPS]
        if bad:
            raise fail("unknown parameter group", expected="any of " + ", ".join(GROUPS), got=bad)
        return list(value)

    @field_validator("loss")
    @classmethod
    def _loss(cls, value: dict[str, float]) -> dict[str, float]:
        from cloudfit.fit.losses import LOSS_TERMS

        if not value:
            raise fail("invalid value", expected="a table of term = weight", got=value)
        for term in value:
            if term not in LOSS_TERMS:
                raise fail("unknown loss term", expected="one of " + ", ".join(LOSS_TERMS), got=term, key=term)
        return value

    @field_validator("prior_g", "prior_albedo")
    @classmethod
    def _mean_sigma(cls, value: list[float]) -> list[float]:
        if not value[1] > 0:
            raise fail("invalid value", expected="[mean, sigma] with sigma > 0", got=value)
        return value

    @field_validator("prior_photo_optical_thickness")
    @classmethod
    def _mean_sigma_or_off(cls, value: list[float]) -> list[float]:
        if not value[1] >= 0:
            raise fail("invalid value", expected="[mean, sigma] with sigma >= 0 (0 = no prior)", got=value)
        return value

    @model_validator(mode="after")
    def _consistent(self) -> "FitOptions":
        from cloudfit.fit.losses import LSQ_TERMS

        if (self.solver in LSQ_SOLVERS or self.final_solver in LSQ_SOLVERS) and \
                not all(k in LSQ_TERMS for k, w in self.loss.items() if w):
            raise fail("least-squares solvers need a sum-of-squares loss", key="loss",
                       expected="only l2 / log_l2 with solver " + str(self.final_solver or self.solver), got=self.loss,
                       fix="use solver adam, lbfgs or bfgs for l1/ssim/ms_ssim")
        if not -0.98 <= self.prior_g[0] <= 0.98:
            raise fail("invalid value", key="prior_g", expected="a mean in [-0.98, 0.98]", got=self.prior_g)
        if not self.prior_albedo[0] < 0:
            raise fail("invalid value", key="prior_albedo", expected="a mean of log10(1 - albedo) below 0",
                       got=self.prior_albedo)
        place = (self.photo_time != "", self.photo_latitude_deg is not None, self.photo_longitude_deg is not None)
        if any(place) and not all(place):
            raise fail("the photo's time and place go together", key="photo_time",
                       expected="photo_time, photo_latitude_deg and photo_longitude_deg all set (or none)",
                       got=dict(photo_time=self.photo_time, photo_latitude_deg=self.photo_latitude_deg,
                                photo_longitude_deg=self.photo_longitude_deg))
        if self.photo_time:
            from cloudfit.solar import parse_time

            try:
                parse_time(self.photo_time)
            except ValueError as exc:
                raise fail(str(exc), key="photo_time", expected="ISO 8601 with a UTC offset", got=self.photo_time) from None
        if self.photo_heading_deg is not None and not all(place) and not self.photo_metadata:
            raise fail("a heading needs the photo's time and place", key="photo_heading_deg",
                       expected="photo_time, photo_latitude_deg and photo_longitude_deg set", got=self.photo_heading_deg)
        if len(self.iters) != self.levels + 1:
            raise fail("invalid value", key="iters", got=self.iters,
                       expected=f"a list of {self.levels + 1} non-negative integers (levels + 1)")
        return self

    def validate(self, file: str | None = None) -> "FitOptions":  # type: ignore[override]
        """Check every option again (e.g. after a list was changed in place); returns self."""
        FitOptions.load(self.model_dump(), file=file)
        return self

    # -- construction -------------------------------------------------------------------------
    @staticmethod
    def from_dict(data: dict[str, Any], file: str | None = None, base: "FitOptions | None" = None) -> "FitOptions":
        """Options from a table (optionally under ``fit``), on top of ``base``'s (default: the defaults)."""
        if "fit" in data and isinstance(data["fit"], dict) and len(data) == 1:
            data = data["fit"]
        values = base.model_dump() if base is not None else {}
        values.update(data)
        return FitOptions.load(values, file=file)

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
        return self.model_dump(exclude_none=True)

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

    def detail_balls_for(self, kind: str) -> int:
        """``detail_balls``, or its default for a target of this kind ("photo" or "render")."""
        if self.detail_balls is not None:
            return int(self.detail_balls)
        return PHOTO_DETAIL_BALLS if kind == "photo" else 0

    def texture_iters_for(self, kind: str) -> int:
        """``texture_iters``, or its default for a target of this kind ("photo" or "render")."""
        if self.texture_iters is not None:
            return int(self.texture_iters)
        return PHOTO_TEXTURE_ITERS if kind == "photo" else 0

    def max_balls_for(self, kind: str) -> int:
        """``max_balls``, or its default for a target of this kind ("photo" or "render")."""
        if self.max_balls is not None:
            return int(self.max_balls)
        return PHOTO_MAX_BALLS if kind == "photo" else RENDER_MAX_BALLS

    def free_groups(self, kind: str) -> tuple[str, ...]:
        if self.free == "auto":
            if kind == "photo":
                return DEFAULT_FREE_PHOTO
            # a render's exposure is known; with a model error its gain is a nuisance with that prior
            return DEFAULT_FREE_RENDER + (("exposure",) if (self.priors and self.model_error > 0) else ())
        return tuple(self.free)
