"""A torch <-> JAX bridge with exact derivatives, for driving the torch forward model with optimistix.

Design (public JAX APIs only: ``jax.pure_callback``, ``jax.custom_jvp``, ``jax.custom_vjp``,
``jax.ShapeDtypeStruct``, ``jax.numpy``, ``jax.enable_x64``)
-----------------------------------------------------------------------------------------------
A torch function ``f: R^P -> R^N`` (here: unconstrained fit parameters (P,) -> weighted residuals
(N,)) is held by a ``TorchFunction`` and exposed to JAX by ``jax_function`` in one of two modes:

* ``mode="jvp"`` (the least-squares solvers LM, Dogleg, Gauss-Newton): a ``jax.custom_jvp`` whose
  value is a ``pure_callback`` to ``f`` and whose JVP rule materialises the Jacobian ``J`` (N, P)
  with one more callback (at the primal point only) and returns the tangent ``J @ t``. ``J`` is a
  primal value, so the tangent is linear in ``t`` and JAX transposes ``J @ t`` by itself:
  ``jax.jvp`` / ``jax.linearize`` / ``jax.jacfwd`` (optimistix's ``jac="fwd"``, lineax's
  materialisation for QR) and ``jax.grad`` / ``jax.vjp`` / ``jax.jacrev`` /
  ``jax.linear_transpose`` of a linearisation (the Dogleg's gradient ``J^T r``) all work, and a
  batch of tangents costs one Jacobian.
* ``mode="vjp"`` (BFGS on the scalar loss): a ``jax.custom_vjp`` whose backward is one torch VJP
  ``J^T v`` (one reverse pass, no Jacobian); reverse mode only (``jax.grad``; ``jax.linearize``
  followed by ``jax.linear_transpose``, as optimistix's BFGS does with ``autodiff_mode="bwd"``).

On the torch side (``TorchFunction``) derivatives come from torch autograd, never finite differences:

* VJP ``J^T v``: one reverse pass (``torch.autograd.grad``) through the retained graph of ``f(u)``;
* JVP ``J t``: the **double-vjp trick**: ``g(w) = J^T w`` is computed with ``create_graph=True``
  (it is linear in the dummy cotangent ``w``), and ``J t = d/dw <g(w), t>`` is one more reverse
  pass through that graph. (``torch.func.jvp`` would be the direct route, but ``grid_sample`` has
  no forward-mode derivative in torch; its double backward exists.) ``check_adjoint`` verifies
  ``<v, J t> = <J^T v, t>`` once before a solver trusts these JVPs.
* the Jacobian (N, P) is ``P`` such JVPs with the unit vectors, cached for the current ``u``.

So a Jacobian costs one forward pass, one double-graph build and ``P`` extra reverse passes: it
scales with the number of parameters, not with the number of pixels. Values are cached for the last
few points, graph and Jacobian for the last one. In ``mode="jvp"`` every linearisation point pays
for its Jacobian (also a trial point the solver then rejects), since a ``custom_jvp`` rule cannot
defer the callback until a product is needed.

Errors: a Python exception must not escape a ``pure_callback`` (undefined behaviour by JAX's
docs), so every host callback catches it, records ``"<callback>: <Type>: <message>"`` in the
``TorchFunction``'s own ``errors`` list (one per solve: nothing global) and returns NaN-filled
outputs plus an int32 status code (``STATUS_OK`` or one of the ``STATUS_*`` flags).
``jax_function(..., with_status=True)`` returns ``(y, status)`` (value and Jacobian failures
OR-ed together); the VJP of ``mode="vjp"`` can only return a NaN gradient (a cotangent has no room
for a status) and is seen through ``errors``. After the JAX computation returns, Python calls
``TorchFunction.check_status(status)``, which raises ``BridgeCallbackError`` with the original
message; the solvers turn it into the fit's ``solver_error`` status.

x64: float64 is needed for the 1e-6 checks and well-conditioned Gauss-Newton steps, but this module
does not touch JAX's global configuration. ``x64()`` is a context manager (``jax.enable_x64(True)``)
that turns it on for the enclosed code only and restores the previous value on exit; the solvers
enter it around every ``init`` / ``step`` / checkpoint load. ``forward`` never imports jax; only
``cloudfit.fit``'s JAX modules do.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import torch

__all__ = ["TorchFunction", "BridgeAdjointError", "BridgeCallbackError", "jax_function", "x64",
           "STATUS_OK", "STATUS_VALUE_FAILED", "STATUS_JACOBIAN_FAILED", "STATUS_VJP_FAILED"]

STATUS_OK = 0
STATUS_VALUE_FAILED = 1  # f(u) raised
STATUS_JACOBIAN_FAILED = 2  # building J(u) raised
STATUS_VJP_FAILED = 4  # J(u)^T v raised
_MAX_ERRORS = 20


class BridgeAdjointError(RuntimeError):
    """The torch model's JVPs (double backward) disagree with its VJPs: forward mode is unavailable."""


class BridgeCallbackError(RuntimeError):
    """The torch function raised inside a JAX callback; the message is the original exception's."""


def x64():
    """Context manager: ``jax_enable_x64`` on inside, the previous value restored on exit (also on
    an exception). Arrays made inside keep their float64 dtype outside; code that traces or creates
    JAX arrays for a float64 solve (``jnp.asarray``, ``jax.jit`` calls) belongs inside."""
    enable: Any = getattr(jax, "enable_x64", None)
    if enable is None:  # pragma: no cover - older JAX spells it jax.experimental.enable_x64
        from jax.experimental import enable_x64 as enable  # type: ignore[attr-defined,no-redef]
    return enable(True)


class TorchFunction:
    """A torch map ``R^P -> R^N`` with cached value, graph, JVPs, VJPs and Jacobian at the last point,
    and the host callbacks of ``jax_function`` (``host_*``: never raise, see the module docstring).

    Args:
        fn: torch function taking a (P,) tensor and returning an (N,) tensor, differentiable by autograd.
        n_in, n_out: P and N.
        dtype: torch dtype in which ``fn`` is evaluated (inputs are cast to it).
        on_value: optional callback ``(u_numpy, y_numpy) -> None`` after every new value (progress, logs).
    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], n_in: int, n_out: int,
                 dtype: torch.dtype = torch.float64, on_value: Callable | None = None):
        self.fn, self.n_in, self.n_out, self.dtype = fn, int(n_in), int(n_out), dtype
        self.on_value = on_value
        self.stats: dict = dict(values=0, graphs=0, jvps=0, vjps=0, jacobians=0)
        self._key: bytes | None = None
        self._value: np.ndarray | None = None
        self._graph: tuple | None = None  # (x, y)
        self._double: tuple | None = None  # (w, gx)
        self._jac: np.ndarray | None = None
        self._recent: "OrderedDict[bytes, np.ndarray]" = OrderedDict()  # values at the last few points
        self.errors: list[str] = []  # what the host callbacks caught, oldest first (at most _MAX_ERRORS)

    # -- cache --------------------------------------------------------------------------------
    def _point(self, u) -> tuple[np.ndarray, bytes]:
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape[0] != self.n_in:
            raise ValueError(f"TorchFunction expects {self.n_in} inputs, got {u.shape[0]}")
        return u, u.tobytes()

    def _select(self, key: bytes) -> None:
        if key != self._key:
            self._key, self._value, self._graph, self._double, self._jac = key, None, None, None, None
            if key in self._recent:
                self._value = self._recent[key]

    def _remember(self, key: bytes, value: np.ndarray) -> None:
        self._recent[key] = value
        self._recent.move_to_end(key)
        while len(self._recent) > 8:
            self._recent.popitem(last=False)

    def clear(self) -> None:
        self._key = self._value = self._graph = self._double = self._jac = None
        self._recent.clear()

    def _tensor(self, u: np.ndarray) -> torch.Tensor:
        return torch.tensor(np.array(u), dtype=self.dtype)

    # -- value, graph -------------------------------------------------------------------------
    def value(self, u) -> np.ndarray:
        u, key = self._point(u)
        if key != self._key and key in self._recent:
            return self._recent[key]  # a recent point: keep the current point's graph and Jacobian
        self._select(key)
        if self._value is None:
            if self._graph is not None:
                y = self._graph[1].detach()
            else:
                with torch.no_grad():
                    y = self.fn(self._tensor(u))
            self._value = y.detach().to(torch.float64).cpu().numpy().reshape(-1)
            self._remember(key, self._value)
            self.stats["values"] += 1
            if self.on_value is not None:
                self.on_value(u, self._value)
        return self._value

    def _first(self, u: np.ndarray, key: bytes):
        self._select(key)
        if self._graph is None:
            x = self._tensor(u).clone().requires_grad_(True)
            y = self.fn(x).reshape(-1)
            if y.shape[0] != self.n_out:
                raise ValueError(f"TorchFunction: fn returned {y.shape[0]} outputs, expected {self.n_out}")
            self._graph = (x, y)
            self.stats["graphs"] += 1
            if self._value is None:
                self._value = y.detach().to(torch.float64).cpu().numpy()
                self._remember(key, self._value)
                self.stats["values"] += 1
                if self.on_value is not None:
                    self.on_value(u, self._value)
        return self._graph

    def _second(self, u: np.ndarray, key: bytes):
        x, y = self._first(u, key)
        if self._double is None:
            # J^T w is linear in w, so any w gives the same d<J^T w, t>/dw = J t; ones rather than
            # zeros, because a zero cotangent makes iterative adjoint solves inside the model (e.g.
            # a conjugate-gradient backward) degenerate
            w = torch.ones_like(y).requires_grad_(True)
            (gx,) = torch.autograd.grad(y, x, w, create_graph=True, allow_unused=True)
            if gx is None:
                gx = torch.zeros_like(x)
            self._double = (w, gx)
        return self._double

    # -- derivatives --------------------------------------------------------------------------
    def _jvp_columns(self, u: np.ndarray, key: bytes, T: np.ndarray) -> np.ndarray:
        w, gx = self._second(u, key)
        out = np.empty((T.shape[0], self.n_out))
        for i, t in enumerate(T):
            if not gx.requires_grad:  # f does not depend on u at all
                out[i] = 0.0
                continue
            (jt,) = torch.autograd.grad(gx, w, torch.tensor(np.array(t), dtype=self.dtype), retain_graph=True,
                                        allow_unused=True)
            out[i] = 0.0 if jt is None else jt.detach().to(torch.float64).cpu().numpy()
            self.stats["jvps"] += 1
        return out

    def check_adjoint(self, u, seed: int = 0, rtol: float = 1e-4) -> float:
        """Check <v, J t> = <J^T v, t> for random t, v at u (one JVP, one VJP) and return the
        relative mismatch; raises ``BridgeAdjointError`` above ``rtol``. The JVP goes through torch's
        double backward: a custom autograd Function whose backward is not itself differentiable
        (computed under no_grad) gives a wrong JVP silently, and this catches it."""
        u, key = self._point(u)
        rng = np.random.default_rng(seed)
        t = rng.standard_normal(self.n_in)
        v = rng.standard_normal(self.n_out)
        saved = self._jac
        self._select(key)
        self._jac = None
        jt = self._jvp_columns(u, key, t[None])[0]
        x, y = self._first(u, key)
        (g,) = torch.autograd.grad(y, x, torch.tensor(v, dtype=self.dtype), retain_graph=True, allow_unused=True)
        jtv = np.zeros(self.n_in) if g is None else g.detach().to(torch.float64).cpu().numpy()
        self._jac = saved
        a, b = float(v @ jt), float(jtv @ t)
        err = abs(a - b) / max(abs(a), abs(b), 1e-300)
        self.stats["adjoint_check"] = err
        if err > rtol:
            raise BridgeAdjointError(
                f"the forward model's double backward is not exact here (<v, J t> = {a:.6g} but <J^T v, t> = {b:.6g}, "
                f"relative mismatch {err:.2g}): some torch autograd.Function's backward is not differentiable, so "
                f"JVPs by the double-vjp trick would be wrong; use a reverse-mode solver (adam, lbfgs, bfgs)")
        return err

    def jacobian(self, u) -> np.ndarray:
        """The Jacobian J (N, P) at u, by P double-vjp JVPs (cached)."""
        u, key = self._point(u)
        self._select(key)
        if self._jac is None:
            self._jac = self._jvp_columns(u, key, np.eye(self.n_in)).T.copy()
            self.stats["jacobians"] += 1
        return self._jac

    def jvp(self, u, T) -> np.ndarray:
        """J(u) t for tangents T (..., P) -> (..., N)."""
        u, key = self._point(u)
        T = np.asarray(T, dtype=np.float64)
        lead = T.shape[:-1]
        T2 = T.reshape(-1, self.n_in)
        self._select(key)
        if self._jac is None and T2.shape[0] >= self.n_in:
            self.jacobian(u)
        if self._jac is not None:
            out = T2 @ self._jac.T
        else:
            out = self._jvp_columns(u, key, T2)
        return out.reshape(*lead, self.n_out)

    def vjp(self, u, V) -> np.ndarray:
        """J(u)^T v for cotangents V (..., N) -> (..., P)."""
        u, key = self._point(u)
        V = np.asarray(V, dtype=np.float64)
        lead = V.shape[:-1]
        V2 = V.reshape(-1, self.n_out)
        self._select(key)
        if self._jac is not None:
            return (V2 @ self._jac).reshape(*lead, self.n_in)
        x, y = self._first(u, key)
        out = np.empty((V2.shape[0], self.n_in))
        for i, v in enumerate(V2):
            if not y.requires_grad:
                out[i] = 0.0
                continue
            (g,) = torch.autograd.grad(y, x, torch.tensor(np.array(v), dtype=self.dtype), retain_graph=True,
                                       allow_unused=True)
            out[i] = 0.0 if g is None else g.detach().to(torch.float64).cpu().numpy()
            self.stats["vjps"] += 1
        return out.reshape(*lead, self.n_in)

    # -- host callbacks for jax.pure_callback: exceptions become NaN outputs + a status code -----
    def _guard(self, code: int, where: str, compute: Callable, shapes: tuple, dtype) -> tuple:
        dtype = np.dtype(dtype)
        try:
            outs = tuple(np.asarray(o, dtype=dtype).reshape(s) for o, s in zip(compute(), shapes, strict=True))
            return (*outs, np.asarray(STATUS_OK, dtype=np.int32))
        except Exception as exc:  # noqa: BLE001 - reported through the status, see check_status
            self.stats["errors"] = self.stats.get("errors", 0) + 1
            if len(self.errors) < _MAX_ERRORS:
                self.errors.append(f"{where}: {type(exc).__name__}: {exc}")
            return (*(np.full(s, np.nan, dtype=dtype) for s in shapes), np.asarray(code, dtype=np.int32))

    def host_value(self, u) -> tuple[np.ndarray, np.ndarray]:
        """u (P,) -> (f(u) (N,), status ()), in u's dtype."""
        return self._guard(STATUS_VALUE_FAILED, "value", lambda: (self.value(u),), ((self.n_out,),), u.dtype)

    def host_value_and_jacobian(self, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """u (P,) -> (f(u) (N,), J(u) (N, P), status ()); a failed Jacobian leaves a good value finite."""
        y, s_value = self.host_value(u)
        J, s_jac = self._guard(STATUS_JACOBIAN_FAILED, "jacobian", lambda: (self.jacobian(u),),
                               ((self.n_out, self.n_in),), u.dtype)
        return y, J, np.asarray(s_value | s_jac, dtype=np.int32)

    def host_vjp(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """u (P,), v (N,) -> (J(u)^T v (P,), status ())."""
        return self._guard(STATUS_VJP_FAILED, "vjp", lambda: (self.vjp(u, v),), ((self.n_in,),), u.dtype)

    def check_status(self, status=STATUS_OK) -> None:
        """Raise ``BridgeCallbackError`` (the first recorded message, and how many more) if ``status``
        (from ``jax_function(..., with_status=True)``) is not ``STATUS_OK`` or a callback recorded an
        error; the record is cleared either way."""
        errors, self.errors = self.errors, []
        code = int(np.bitwise_or.reduce(np.asarray(status, dtype=np.int64).reshape(-1), initial=STATUS_OK))
        if code == STATUS_OK and not errors:
            return
        msg = errors[0] if errors else f"bridge status {code} without a recorded message"
        if len(errors) > 1:
            msg += f" (and {len(errors) - 1} more callback errors)"
        raise BridgeCallbackError(msg)


# ---------------------------------------------------------------------------------------------
# JAX side
# ---------------------------------------------------------------------------------------------

_STATUS = jax.ShapeDtypeStruct((), jnp.int32)
_NO_TANGENT = np.zeros((), dtype=jax.dtypes.float0)  # the tangent of an integer output


def jax_function(fun: TorchFunction, mode: str = "jvp", with_status: bool = False) -> Callable:
    """The JAX function ``u (P,) -> f(u) (N,)`` backed by ``fun`` (jit-able, vmap-able).

    Args:
        fun: the torch side; its ``errors`` collect what the callbacks caught.
        mode: ``"jvp"``: ``jax.custom_jvp`` with tangent ``J(u) @ t`` (forward and, by JAX's own
            transposition, reverse mode; the least-squares solvers); ``"vjp"``: ``jax.custom_vjp``
            whose backward is one torch VJP (reverse mode only; BFGS).
        with_status: return ``(y (N,), status int32 ())`` instead of ``y``; ``status`` is
            ``STATUS_OK`` or the OR of the ``STATUS_*`` flags of the callbacks that failed (their
            outputs are then NaN). Pass it to ``fun.check_status`` once the computation returned.

    Inputs must have shape (P,) (``jax.vmap`` for batches); non-float inputs are cast to JAX's
    default float. Outputs have the input's dtype: call under ``x64()`` for float64.
    """
    if mode not in ("jvp", "vjp"):
        raise ValueError(f"mode must be 'jvp' or 'vjp', got {mode!r}")
    P, N = fun.n_in, fun.n_out

    def value(u):  # (P,) -> ((N,), status)
        return jax.pure_callback(fun.host_value, (jax.ShapeDtypeStruct((N,), u.dtype), _STATUS), u,
                                 vmap_method="sequential")

    core: Any  # a jax.custom_jvp or a jax.custom_vjp
    if mode == "jvp":
        core = jax.custom_jvp(value)

        @core.defjvp
        def _jvp(primals, tangents):
            (u,), (t,) = primals, tangents
            y, J, status = jax.pure_callback(
                fun.host_value_and_jacobian,
                (jax.ShapeDtypeStruct((N,), u.dtype), jax.ShapeDtypeStruct((N, P), u.dtype), _STATUS), u,
                vmap_method="sequential")
            return (y, status), (J @ t, _NO_TANGENT)  # linear in t: JAX transposes it to J^T @ ct
    else:
        core = jax.custom_vjp(value)

        def _fwd(u):
            return value(u), u

        def _bwd(u, ct):
            v, _ = ct  # the status output's cotangent (float0) carries nothing
            g, _ = jax.pure_callback(fun.host_vjp, (jax.ShapeDtypeStruct((P,), u.dtype), _STATUS), u,
                                     v.astype(u.dtype), vmap_method="sequential")
            return (g,)  # NaN on failure; the message is in fun.errors

        core.defvjp(_fwd, _bwd)

    def f(u):
        u = jnp.asarray(u)
        if not jnp.issubdtype(u.dtype, jnp.floating):
            u = u.astype(jnp.result_type(float))
        if u.shape != (P,):
            raise TypeError(f"torch function expects inputs of shape ({P},), got {u.shape} (jax.vmap for batches)")
        y, status = core(u)
        return (y, status) if with_status else y

    return f
