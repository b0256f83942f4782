"""optimistix solvers (JAX) driving the torch forward model through ``jax_bridge``.

* ``lm``: ``optimistix.LevenbergMarquardt`` (damped Gauss-Newton, QR of [J; sqrt(lambda) I]);
* ``dogleg``: ``optimistix.Dogleg`` (trust region between the Gauss-Newton and Cauchy steps);
* ``gauss_newton``: ``optimistix.GaussNewton`` (undamped, QR least-squares step);
* ``bfgs``: ``optimistix.BFGS`` on the scalar loss (any loss terms; reverse-mode gradient).

The least-squares solvers run with their default ``options={"jac": "fwd"}``: ``jax.linearize``
of the residual function (the bridge's ``mode="jvp"``: a ``custom_jvp`` with tangent ``J @ t``),
so each linearisation point materialises the Jacobian once (one host call, P double-vjp JVPs in
torch) and the QR factorisation, the Dogleg's gradient ``J^T r`` (JAX's transpose of ``J @ t``)
and the other products are matrix products. BFGS asks for ``autodiff_mode="bwd"`` on the bridge's
``mode="vjp"`` (a ``custom_vjp``): one torch reverse pass per gradient.

Before a least-squares solver starts, the bridge checks the adjoint identity <v, J t> = <J^T v, t>
once (one JVP, one VJP): if the forward model's double backward is not exact (a custom autograd
Function with a non-differentiable backward), it raises ``BridgeAdjointError`` and the fit loop
falls back to L-BFGS for that stage, saying so in the solver message.

The solvers are stepped from Python (``solver.init`` / ``step`` / ``terminate``, each jitted once
per stage with ``equinox.filter_jit``), so the fit loop can record the loss, checkpoint the
solver state (its array leaves) and resume, exactly like the torch solvers. ``message`` is
optimistix's own ``RESULTS`` text.

float64: every JAX call here runs inside the bridge's ``x64()`` context (JAX's global setting is
left as it was). Errors: the objective's exceptions never cross the JAX callbacks; the bridge's
status (returned as the solver's ``aux``) and its per-solve error record are checked after each
step, and a failure ends the step with a NaN loss and ``message = "solver error: <callback>: <the
original exception>"``, which the fit loop reports as ``FitStatus.solver_error``.
"""

from __future__ import annotations

import math
from typing import Any, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import torch

from cloudfit.fit.jax_bridge import BridgeCallbackError, TorchFunction, jax_function, x64
from cloudfit.fit.torch_solvers import StageSolver


def results_message(result) -> tuple[str, str]:
    """(name, readable message) of an optimistix RESULTS value."""
    # RESULTS[value] is equinox's Enumeration lookup of the message (mypy reads it as a generic alias)
    msg = cast(str, optx.RESULTS[result])  # type: ignore[misc]
    name = "successful"
    for n in ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence", "singular",
              "breakdown", "stagnation"):
        item = getattr(optx.RESULTS, n, None)
        if item is not None and bool(result == item):
            name = n
            break
    return name, (msg or "successful")


class OptimistixSolver(StageSolver):
    def __init__(self, objective, u0, options, n_iters, kind: str):
        super().__init__(objective, u0, options, n_iters)
        self.name = kind
        self.kind = kind
        P = int(self.u.numel())
        self.solver: Any  # an optimistix minimiser (bfgs) or least-squares solver
        f_shape: tuple[int, ...]
        if kind == "bfgs":
            self.tf = TorchFunction(lambda u: objective.loss(u).reshape(1), P, 1, dtype=torch.float64)
            f = jax_function(self.tf, mode="vjp", with_status=True)

            def fn(y, args):  # aux: the bridge's status, as a float (optimistix linearises its aux too)
                out, status = f(y)
                return out[0], status.astype(y.dtype)

            self.solver = optx.BFGS(rtol=options.rtol, atol=options.atol)
            self.opts = {"autodiff_mode": "bwd"}
            f_shape = ()
        else:
            N = objective.num_residuals()
            self.tf = TorchFunction(objective.residuals, P, N, dtype=torch.float64)
            f = jax_function(self.tf, mode="jvp", with_status=True)

            def fn(y, args):
                out, status = f(y)
                return out, status.astype(y.dtype)

            cls = {"lm": optx.LevenbergMarquardt, "dogleg": optx.Dogleg, "gauss_newton": optx.GaussNewton}[kind]
            self.solver = cls(rtol=options.rtol, atol=options.atol)
            self.opts = {"jac": "fwd"}
            f_shape = (N,)
        if kind != "bfgs":
            # forward mode goes through torch's double backward: check it is exact before trusting it
            self.tf.check_adjoint(self.u.numpy())
        self.fn = fn
        self.tags: frozenset = frozenset()
        with x64():
            self.y = jnp.asarray(self.u.numpy())
            f_struct = jax.ShapeDtypeStruct(f_shape, jnp.float64)
            aux_struct = jax.ShapeDtypeStruct((), jnp.float64)
            self.state = self.solver.init(fn, self.y, None, self.opts, f_struct, aux_struct, self.tags)
        self._step = eqx.filter_jit(lambda y, st: self.solver.step(self.fn, y, None, self.opts, st, self.tags))
        self._term = eqx.filter_jit(lambda y, st: self.solver.terminate(self.fn, y, None, self.opts, st, self.tags))
        self.message = "running"
        self.result_name = "running"

    def _loss_at(self, y) -> float:
        u = np.asarray(y, dtype=np.float64)
        if self.kind == "bfgs":
            return float(self.tf.value(u)[0])
        r = self.tf.value(u)
        return float(np.sum(r * r))

    def _fail(self, text: str):
        self.message = f"solver error: {text}"[:500]
        self.result_name = "error"
        return float("nan"), False

    def step(self):
        try:
            with x64():
                done, result = self._term(self.y, self.state)
                done = bool(done)
                if not done:
                    y, state, status = self._step(self.y, self.state)
                    y_np = np.asarray(y)
            if done:
                self.result_name, self.message = results_message(result)
                return self._loss_at(self.y), True
            self.tf.check_status(np.asarray(status).astype(np.int64))  # raises what a callback caught
        except BridgeCallbackError as exc:
            return self._fail(str(exc))
        except Exception as exc:  # noqa: BLE001 - tracing/compilation errors, never one from inside a callback
            return self._fail(f"{type(exc).__name__}: {exc}")
        self.iteration += 1
        if not np.isfinite(y_np).all():
            return float("nan"), False
        self.y, self.state = y, state
        self.u = torch.as_tensor(y_np.copy(), dtype=torch.float64)
        self.message = (f"{type(self.solver).__name__}: {self.iteration} steps taken; optimistix's termination "
                        f"test not met yet (iteration budget of the stage)")
        try:
            loss = self._loss_at(y_np)
        except Exception as exc:  # noqa: BLE001 - the torch objective raised outside JAX
            return self._fail(f"value: {type(exc).__name__}: {exc}")
        if math.isfinite(loss):
            self.last_finite_u = self.u.clone()
        return loss, False

    def state_dict(self):
        from cloudfit.fit.checkpoint import serialise_pytree

        d = super().state_dict()
        with x64():
            d["jax_state"] = serialise_pytree(self.state)
        d["y"] = torch.as_tensor(np.asarray(self.y, dtype=np.float64).copy())
        return d

    def load_state_dict(self, d):
        from cloudfit.fit.checkpoint import deserialise_pytree

        super().load_state_dict(d)
        with x64():  # outside it the float64 leaves would be read back as float32
            self.y = jnp.asarray(np.asarray(d["y"], dtype=np.float64))
            self.state = deserialise_pytree(d["jax_state"], self.state)


def make_jax_solver(name: str, objective, u0, options, n_iters) -> OptimistixSolver:
    if name not in ("lm", "dogleg", "gauss_newton", "bfgs"):
        raise ValueError(f"not an optimistix solver: {name}")
    return OptimistixSolver(objective, u0, options, n_iters, name)
