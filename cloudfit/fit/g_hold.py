"""``hold_g_below_information``: g held at its prior's mean in the last stage where the image does not
determine it (docs/fitting.md, "g held where the image does not determine it"). The decision is the
Laplace posterior's information fraction on g over g and what trades against it
(``uncertainty.OPTICS_GROUPS``, the density and size scales), taken at the last stage's start and,
where that stage ran with g free, again at its end (then the stage runs once more with g held)."""

from __future__ import annotations

import dataclasses

from cloudfit.fit.params import FitParameters
from cloudfit.fit.priors import stage_prior_weight
from cloudfit.fit.uncertainty import uncertainties


class GHold:
    """The fit's g-hold decisions; writes them to ``info["g_hold"]`` and the ``structure`` log.

    Args:
        options: the fit's ``FitOptions``; priors: its priors (the hold needs a g prior).
        info, structure: the fit's info dict and structure log (appended to).
        objective_for: (state, params, stage, u_prior) -> the stage's objective.
        models: every view's ``SceneModel`` (their settings are tightened for the posterior).
        param_kw: ``FitParameters.for_state``'s bounds; last_stage: the full-size stage's index."""

    def __init__(self, options, priors, info: dict, structure: list, objective_for, models, param_kw: dict,
                 last_stage: int):
        self.options, self.priors, self.info, self.structure = options, priors, info, structure
        self.objective_for, self.models, self.param_kw, self.last_stage = objective_for, models, param_kw, last_stage

    @property
    def enabled(self) -> bool:
        return self.options.hold_g_below_information > 0 and any(p.quantity == "g" for p in self.priors)

    def information(self, obj, u) -> float | None:
        """g's information fraction in the Laplace posterior of ``obj`` at u over g and what trades
        against it (albedo, extinction, exposure, the density and size scales; None if it fails)."""
        current = self.models[0].settings  # exact JVPs need the tight solves of the final posterior
        tight = dataclasses.replace(current, ordinates_tol=min(current.ordinates_tol,
                                                               self.options.uncertainty_ordinates_tol))
        for m in self.models:
            m.settings = tight
        try:
            unc = uncertainties(obj, u, "optics", self.options.noise_block_px)
            return float(unc["_meta"]["determination"]["g"]["information_fraction"])
        except Exception as exc:  # keeps what an earlier check decided
            self.info.setdefault("g_hold", dict(held=False))["error"] = f"{type(exc).__name__}: {exc}"
            return None
        finally:
            for m in self.models:
                m.settings = current

    def undetermined_at_start(self, state, groups, stage) -> bool:
        """Whether the image leaves g to its prior at the stage's start, g free with its prior."""
        if not self.enabled:
            return False
        if self.info.get("g_hold", {}).get("decided_at") == "end":  # the stage's rerun after the end check
            return True
        threshold = self.options.hold_g_below_information
        params = FitParameters.for_state(groups, state, **self.param_kw)
        u0 = params.pack(state)
        obj = self.objective_for(state, params, stage, u0)
        obj.with_prior_weight(stage_prior_weight(obj, u0, self.options.noise_block_px)["variance"])
        frac = self.information(obj, u0)
        if frac is None:  # the check is advice: without it g stays free
            return False
        held = frac < threshold
        self.info["g_hold"] = dict(held=held, information_fraction=frac, threshold=threshold, value=float(state.g),
                                   decided_at="start")
        self.structure.append(dict(stage=stage, action="g held" if held else "g free", balls=state.num_balls,
                                   criterion=f"the image's information fraction on g at the stage's start {frac:.2f} "
                                             f"{'<' if held else '>='} hold_g_below_information {threshold:g}"))
        return held

    def left_to_prior_at_end(self, obj, u, num_balls: int) -> bool:
        """After a last stage with g free: whether the image determines the g it ended at (the start's
        check saw another g; backlit, g's information at 0.85 can be high and at the value the fit
        moved to low). If not, the stage is to be run again with g held."""
        if not self.enabled:
            return False
        threshold = self.options.hold_g_below_information
        frac = self.information(obj, u)
        if frac is None or frac >= threshold:
            if frac is not None:
                self.info.setdefault("g_hold", {})["information_fraction_at_end"] = frac
            return False
        start = self.info.get("g_hold", {})
        self.info["g_hold"] = dict(held=True, information_fraction=frac, threshold=threshold,
                                   value=float(self.options.prior_g[0]), decided_at="end",
                                   information_fraction_at_start=start.get("information_fraction"),
                                   g_at_end_of_free_stage=float(obj.params.unpack(u, obj.base).g))
        self.structure.append(dict(stage=self.last_stage, action="g held (rerun)", balls=num_balls,
                                   criterion=f"the image's information fraction on g at the stage's end {frac:.2f} < "
                                             f"hold_g_below_information {threshold:g} (at its start "
                                             f"{start.get('information_fraction', float('nan')):.2f}): the stage "
                                             f"again from its start with g held at the prior's mean"))
        return True
