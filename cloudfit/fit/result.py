"""One result type for every solver, with a readable status (like optimistix's RESULTS)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from cloudfit.fit.params import CloudState, FitParameters


class FitStatus(enum.Enum):
    """How a fit ended; ``.message`` is the readable text."""

    converged = "converged: the solver's convergence test was met"
    max_iterations = "finished: every stage used its iteration budget (no convergence test fired)"
    time_limit = "stopped: the time limit was reached; the best parameters so far are reported"
    diverged = ("diverged: the loss grew past divergence_factor x its stage's initial value; "
                "the best parameters so far are reported")
    nan = "failed: the loss or its gradient became NaN or infinite; the last finite parameters are reported"
    no_cloud = "no cloud: the target's cloud mask is empty, there is nothing to fit"
    poor_fit = ("poor fit: the fitted cloud leaves most of the masked region's radiance unexplained; the mask "
                "may hold no cloud (haze, glare, ground): check the mask image or give --mask")
    solver_error = "failed: the solver reported an error (see solver_message)"

    @property
    def message(self) -> str:
        return self.value

    @property
    def ok(self) -> bool:
        return self in (FitStatus.converged, FitStatus.max_iterations, FitStatus.time_limit)

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 3


@dataclass
class FitResult:
    """Outcome of ``cloudfit.fit.fit``.

    ``status`` is a ``FitStatus``; ``message`` adds where/why (iteration, solver text). ``state`` is
    the fitted ``CloudState``; ``history`` rows are dicts (iteration, time_s, loss, stage, level,
    balls); ``structure`` lists the grow/prune decisions; ``uncertainty`` maps each free parameter
    to its value and 1-sigma from the Gauss-Newton Hessian J^T J at the optimum. ``texture_density``:
    the voxel texture round's ``DensityGrid`` where it ran (``fit_image`` and the metrics are then its;
    ``metrics["metaball"]`` holds the metaball model's)."""

    status: FitStatus
    message: str
    solver: str
    loss: float = float("nan")
    time_s: float = 0.0
    iterations: int = 0
    evaluations: int = 0
    state: CloudState | None = None
    params: FitParameters | None = None
    history: list = field(default_factory=list)
    structure: list = field(default_factory=list)
    uncertainty: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    solver_message: str = ""
    fit_image: np.ndarray | None = None
    fit_alpha: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    view_images: list = field(default_factory=list)  # [(image (H, W, 3), alpha (H, W))] per view (view 0 = fit_image)
    # the voxel texture round's density grid (cloudfit.fit.texture), when it ran: fit_image is its image
    texture_density: Any = None

    @property
    def success(self) -> bool:
        return self.status.ok

    @property
    def num_balls(self) -> int:
        return 0 if self.state is None else int(self.state.num_balls)

    def summary(self) -> str:
        lines = [f"status: {self.status.name} - {self.message}"]
        if self.solver_message:
            lines.append(f"solver ({self.solver}): {self.solver_message}")
        lines.append(f"loss {self.loss:.4g} after {self.iterations} iterations in {self.time_s:.1f} s; "
                     f"{self.num_balls} balls")
        for k in ("image_rel_rmse", "cloud_rel_rmse", "ssim"):
            if k in self.metrics:
                lines.append(f"{k}: {self.metrics[k]:.4g}")
        tex = self.info.get("texture")
        if tex and "metaball" in self.metrics:  # the image above is the textured cloud's
            lines.append(f"voxel texture round: {tex['iterations']} iterations ({tex['stopped_by']}, {tex['time_s']:.0f} s); "
                         f"the metaballs alone: cloud_rel_rmse {self.metrics['metaball']['cloud_rel_rmse']:.4g} "
                         f"(the parameters below are theirs)")
        for k in ("g", "albedo", "log10_one_minus_albedo", "optical_thickness", "extinction", "exposure",
                  "density_scale_log"):
            if k in self.uncertainty:
                u = self.uncertainty[k]
                extra = ""
                if "model_shift" in u:  # the posterior's sigma and the model check's shift, in quadrature
                    extra = (f" (posterior {u['sigma_laplace']:.2g}, model shift {u['model_shift']:+.2g}"
                             f"{': model-limited' if u.get('model_limited') else ''})")
                lines.append(f"{k} = {u['value']:.4f} +- {u['sigma']:.2g}{extra}")
        meta = self.uncertainty.get("_meta", {})
        if "error" in meta.get("model_check", {}):  # the sigmas above are the posterior's alone
            lines.append(f"{meta['model_check']['error']} (the sigmas are the posterior's, without the model's error)")
        for q, d in meta.get("determination", {}).items():
            frac = d.get("information_fraction")
            lines.append(f"{q}: {d['statement']}" + (
                "" if frac is None else f" (information fraction at the optimum {frac:.2f})" if d.get("held")
                else f" (information fraction {frac:.2f})"))
        for k, c in meta.get("correlations", {}).items():
            lines.append(f"correlation {k}: {c:+.2f}")
        vis = self.info.get("visibility", {})
        if "statement" in vis:
            lines.append(f"cloud interior: {vis['statement']}")
        return "\n".join(lines)
