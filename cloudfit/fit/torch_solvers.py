"""torch solvers: Adam and L-BFGS on the unconstrained vector, one ``step()`` per iteration.

Every solver of the fit loop (these and ``jax_solvers``) has the same small interface:

* ``StageSolver(objective, u0, options, n_iters)``;
* ``step() -> (loss, converged)``: one iteration; ``loss`` is the objective at the iterate the step
  started from (Adam) or arrived at (L-BFGS, optimistix), NaN/inf when the evaluation failed;
* ``u``: the current iterate (float64 tensor); ``last_finite_u``: the last iterate with a finite loss;
* ``state_dict()`` / ``load_state_dict()`` for checkpoints; ``message``: readable solver text.
"""

from __future__ import annotations

import math

import torch


class StageSolver:
    name = "base"
    fallback: str | None = None  # set by the driver when this solver stands in for the one asked for

    def __init__(self, objective, u0: torch.Tensor, options, n_iters: int):
        self.objective, self.options, self.n_iters = objective, options, int(n_iters)
        self.u = u0.detach().to(torch.float64).clone()
        self.last_finite_u = self.u.clone()
        self.message = ""
        self.iteration = 0

    def step(self) -> tuple[float, bool]:  # pragma: no cover - interface
        raise NotImplementedError

    def state_dict(self) -> dict:
        return dict(u=self.u.clone(), last_finite_u=self.last_finite_u.clone(), iteration=self.iteration,
                    message=self.message)

    def load_state_dict(self, d: dict) -> None:
        self.u = d["u"].clone()
        self.last_finite_u = d["last_finite_u"].clone()
        self.iteration = d["iteration"]
        self.message = d.get("message", "")


def _finite(x: torch.Tensor) -> bool:
    return bool(torch.isfinite(x).all())


class _Schedule:
    """Learning-rate factor: linear warm-up, then exponential decay to ``decay`` at ``n`` steps."""

    def __init__(self, warmup: int, decay: float, n: int):
        self.warmup, self.decay, self.n = int(warmup), float(decay), max(int(n), 1)

    def __call__(self, k: int) -> float:
        return min(1.0, (k + 1) / self.warmup) * self.decay ** (k / self.n)


class AdamSolver(StageSolver):
    """Adam (torch.optim.Adam) with a linear warm-up over the first ``WARMUP`` iterations of a
    stage (fresh Adam moments make the first steps move every coordinate by the full learning
    rate, whatever its gradient) and then an exponential decay to ``lr x lr_decay`` at the stage's
    end; no convergence test (fixed iteration budget)."""

    WARMUP = 10

    name = "adam"

    def __init__(self, objective, u0, options, n_iters):
        super().__init__(objective, u0, options, n_iters)
        self.u.requires_grad_(True)
        self.opt = torch.optim.Adam([self.u], lr=options.lr)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, _Schedule(self.WARMUP, options.lr_decay, n_iters))
        self.message = "Adam: fixed iteration budget"

    def step(self):
        self.opt.zero_grad(set_to_none=True)
        loss = self.objective.loss(self.u)
        if not _finite(loss):
            return float("nan"), False
        loss.backward()
        if self.u.grad is None or not _finite(self.u.grad):
            return float("nan"), False
        self.last_finite_u = self.u.detach().clone()
        self.opt.step()
        self.sched.step()
        self.iteration += 1
        return float(loss.detach()), False

    def state_dict(self):
        d = super().state_dict()
        d["u"] = self.u.detach().clone()
        d["opt"] = self.opt.state_dict()
        d["sched"] = self.sched.state_dict()
        return d

    def load_state_dict(self, d):
        super().load_state_dict(d)
        self.u = d["u"].clone().requires_grad_(True)
        self.opt = torch.optim.Adam([self.u], lr=self.options.lr)
        # the scheduler's constructor sets the rate to its step-0 value: build it first, then restore
        # the optimizer (its param groups carry the current rate) and the scheduler's counter
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, _Schedule(self.WARMUP, self.options.lr_decay,
                                                                             self.n_iters))
        self.opt.load_state_dict(d["opt"])
        self.sched.load_state_dict(d["sched"])


class LBFGSSolver(StageSolver):
    """L-BFGS (torch.optim.LBFGS, strong-Wolfe line search); one outer iteration per ``step``.
    Converged when the loss changes by less than ``rtol`` (relative) for 3 iterations running or
    the gradient's max-norm falls below ``atol``."""

    name = "lbfgs"

    def __init__(self, objective, u0, options, n_iters):
        super().__init__(objective, u0, options, n_iters)
        self.u.requires_grad_(True)
        self.opt = self._make()
        self.prev_loss = None
        self.flat_count = 0
        self.message = "L-BFGS running"

    def _make(self):
        return torch.optim.LBFGS([self.u], lr=1.0, max_iter=1, max_eval=25, history_size=self.options.lbfgs_history,
                                 line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0)

    def step(self):
        bad = {"flag": False}

        def closure():
            self.opt.zero_grad(set_to_none=True)
            loss = self.objective.loss(self.u)
            if not _finite(loss):
                bad["flag"] = True
                return torch.tensor(float("inf"), dtype=torch.float64)
            loss.backward()
            assert self.u.grad is not None  # filled by the backward pass
            if not _finite(self.u.grad):
                bad["flag"] = True
                self.u.grad = torch.zeros_like(self.u)
                return torch.tensor(float("inf"), dtype=torch.float64)
            return loss

        before = self.u.detach().clone()
        self.opt.step(closure)
        self.iteration += 1
        if bad["flag"] or not _finite(self.u.detach()):
            with torch.no_grad():
                self.u.copy_(before)
            return float("nan"), False
        with torch.no_grad():
            loss = float(self.objective.loss(self.u.detach()))
        if not math.isfinite(loss):
            return float("nan"), False
        self.last_finite_u = self.u.detach().clone()
        grad = self.opt.state[self.u].get("prev_flat_grad") if self.u in self.opt.state else None
        if self.prev_loss is not None and abs(self.prev_loss - loss) <= self.options.rtol * abs(self.prev_loss):
            self.flat_count += 1
        else:
            self.flat_count = 0
        self.prev_loss = loss
        converged = self.flat_count >= 3 or (grad is not None and float(grad.abs().max()) <= self.options.atol)
        if converged:
            self.message = "L-BFGS: loss change below rtol for 3 iterations (or gradient below atol)"
        return loss, converged

    def state_dict(self):
        d = super().state_dict()
        d["u"] = self.u.detach().clone()
        d["opt"] = self.opt.state_dict()
        d["prev_loss"], d["flat_count"] = self.prev_loss, self.flat_count
        return d

    def load_state_dict(self, d):
        super().load_state_dict(d)
        self.u = d["u"].clone().requires_grad_(True)
        self.opt = self._make()
        self.opt.load_state_dict(d["opt"])
        self.prev_loss, self.flat_count = d["prev_loss"], d["flat_count"]


def make_torch_solver(name: str, objective, u0, options, n_iters) -> StageSolver:
    if name == "adam":
        return AdamSolver(objective, u0, options, n_iters)
    if name == "lbfgs":
        return LBFGSSolver(objective, u0, options, n_iters)
    raise ValueError(f"not a torch solver: {name}")


def make_solver(name, objective, u0, options, n_iters):
    """The stage's solver by name: torch's Adam / L-BFGS here, the optimistix ones through the JAX
    bridge (``jax_solvers``); torch L-BFGS instead, with the reason in ``message`` (and ``fallback``),
    where JAX is not installed or the bridge's adjoint check fails."""
    if name in ("adam", "lbfgs"):
        return make_torch_solver(name, objective, u0, options, n_iters)
    try:
        from cloudfit.fit.jax_bridge import BridgeAdjointError
        from cloudfit.fit.jax_solvers import make_jax_solver
    except ImportError as exc:  # pragma: no cover - jax / optimistix not installed
        solver = make_torch_solver("lbfgs", objective, u0, options, n_iters)
        solver.message = f"optimistix unavailable ({exc}); used torch L-BFGS instead of {name}"
        return solver
    try:
        return make_jax_solver(name, objective, u0, options, n_iters)
    except BridgeAdjointError as exc:
        solver = make_torch_solver("lbfgs", objective, u0, options, n_iters)
        solver.fallback = f"{name} -> lbfgs: {exc}"
        solver.message = f"used torch L-BFGS instead of {name}: {exc}"
        return solver
