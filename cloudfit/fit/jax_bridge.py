"""A torch <-> JAX bridge with exact derivatives, for driving the torch forward model with optimistix.

Design
------
A torch function ``f: R^P -> R^N`` (here: unconstrained fit parameters -> weighted residuals) is
exposed to JAX as three custom JAX primitives whose implementations call back into torch on the
host (``jax.pure_callback``):

* ``torch_call_p(u)      -> f(u)``                 value;
* ``torch_jvp_p(u, t)    -> J(u) t``               linear in ``t``; its transpose is ``torch_vjp_p``;
* ``torch_vjp_p(u, v)    -> J(u)^T v``             linear in ``v``; its transpose is ``torch_jvp_p``.

``torch_call_p``'s JVP rule emits ``torch_jvp_p``; because ``torch_jvp_p`` has a transpose rule, the
*same* JAX function works under forward mode (``jax.jvp``, ``jax.linearize``, ``jax.jacfwd``: what
optimistix's least-squares solvers use with their default ``jac="fwd"``), reverse mode
(``jax.grad``, ``jax.vjp``, ``jax.linear_transpose`` of a linearisation: what ``BFGS`` and the
Dogleg's gradient use) and ``jax.vmap`` over tangents (batching rule: a whole batch of tangents is
one host call). A plain ``jax.custom_vjp`` cannot serve forward mode, and a ``jax.custom_jvp``
whose tangent is a ``pure_callback`` cannot be transposed; primitives with both rules can do both.

On the torch side (``TorchFunction``) everything is computed by torch autograd, never by finite
differences:

* VJP ``J^T v``: one reverse pass (``torch.autograd.grad``) through the retained graph of ``f(u)``;
* JVP ``J t``: the **double-vjp trick**: ``g(w) = J^T w`` is computed with ``create_graph=True``
  (it is linear in the dummy cotangent ``w``), and ``J t = d/dw <g(w), t>`` is one more reverse
  pass through that graph. (``torch.func.jvp`` / forward-mode AD would be the direct route, but
  ``grid_sample`` has no forward-mode derivative in torch; its double backward exists.)
* when a batch of at least ``P`` tangents arrives (``jax.jacfwd``, a QR factorisation in
  optimistix), the Jacobian ``J`` (N x P) is materialised by ``P`` such JVPs with the unit vectors
  and cached for the current ``u``; later JVPs and VJPs at the same point are matrix products.

So the cost of a Jacobian is one forward pass, one double-graph build and ``P`` extra reverse
passes: it scales with the number of parameters, not with the number of pixels. Everything is
cached for the last point ``u`` (a solver re-linearising at a rejected step's origin pays nothing).

x64: importing this module turns on ``jax_enable_x64`` (float64 is needed for the 1e-6 checks and
for well-conditioned Gauss-Newton steps). ``forward`` never imports jax; only ``cloudfit.fit``'s
JAX modules do.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable

import numpy as np
import torch

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
from jax.extend.core import Primitive  # noqa: E402
from jax.interpreters import ad, batching, mlir  # noqa: E402

__all__ = ["TorchFunction", "BridgeAdjointError", "jax_function", "torch_call_p", "torch_jvp_p", "torch_vjp_p"]


class BridgeAdjointError(RuntimeError):
    """The torch model's JVPs (double backward) disagree with its VJPs: forward mode is unavailable."""


class TorchFunction:
    """A torch map ``R^P -> R^N`` with cached value, graph, JVPs, VJPs and Jacobian at the last point.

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


# ---------------------------------------------------------------------------------------------
# JAX primitives
# ---------------------------------------------------------------------------------------------

torch_call_p = Primitive("torch_call")
torch_jvp_p = Primitive("torch_jvp")
torch_vjp_p = Primitive("torch_vjp")


def _out_dtype(aval_dtype):
    return jnp.dtype(aval_dtype) if jnp.issubdtype(aval_dtype, jnp.floating) else jnp.float64


def _call_impl(u, *, fun: TorchFunction):
    lead = u.shape[:-1]

    def host(u_):
        u_ = np.asarray(u_)
        if u_.ndim == 1:
            return fun.value(u_).astype(u_.dtype)
        flat = u_.reshape(-1, fun.n_in)
        return np.stack([fun.value(x) for x in flat]).reshape(*u_.shape[:-1], fun.n_out).astype(u_.dtype)

    return jax.pure_callback(host, jax.ShapeDtypeStruct((*lead, fun.n_out), _out_dtype(u.dtype)), u,
                             vmap_method="sequential")


def _jvp_impl(u, t, *, fun: TorchFunction):
    def host(u_, t_):
        return fun.jvp(np.asarray(u_), np.asarray(t_)).astype(np.asarray(t_).dtype)

    return jax.pure_callback(host, jax.ShapeDtypeStruct((*t.shape[:-1], fun.n_out), _out_dtype(t.dtype)), u, t,
                             vmap_method="sequential")


def _vjp_impl(u, v, *, fun: TorchFunction):
    def host(u_, v_):
        return fun.vjp(np.asarray(u_), np.asarray(v_)).astype(np.asarray(v_).dtype)

    return jax.pure_callback(host, jax.ShapeDtypeStruct((*v.shape[:-1], fun.n_in), _out_dtype(v.dtype)), u, v,
                             vmap_method="sequential")


def _check_u(u, fun: TorchFunction):
    if u.shape[-1] != fun.n_in:
        raise TypeError(f"torch function expects inputs of size {fun.n_in}, got shape {u.shape}")


def _call_abstract(u, *, fun):
    _check_u(u, fun)
    return jax.core.ShapedArray((*u.shape[:-1], fun.n_out), _out_dtype(u.dtype))


def _jvp_abstract(u, t, *, fun):
    _check_u(u, fun)
    if t.shape[-1] != fun.n_in:
        raise TypeError(f"tangent must end in {fun.n_in}, got {t.shape}")
    return jax.core.ShapedArray((*t.shape[:-1], fun.n_out), _out_dtype(t.dtype))


def _vjp_abstract(u, v, *, fun):
    _check_u(u, fun)
    if v.shape[-1] != fun.n_out:
        raise TypeError(f"cotangent must end in {fun.n_out}, got {v.shape}")
    return jax.core.ShapedArray((*v.shape[:-1], fun.n_in), _out_dtype(v.dtype))


for _p, _impl, _abs in ((torch_call_p, _call_impl, _call_abstract), (torch_jvp_p, _jvp_impl, _jvp_abstract),
                        (torch_vjp_p, _vjp_impl, _vjp_abstract)):
    _p.def_impl(_impl)
    _p.def_abstract_eval(_abs)
    mlir.register_lowering(_p, mlir.lower_fun(_impl, multiple_results=False))


def _zero_like_out(aval):
    return ad.Zero(aval.to_tangent_aval()) if hasattr(aval, "to_tangent_aval") else ad.Zero(aval)


# forward mode: d f(u)[t] = J(u) t
def _call_jvp(primals, tangents, *, fun):
    (u,), (t,) = primals, tangents
    y = torch_call_p.bind(u, fun=fun)
    if type(t) is ad.Zero:
        return y, ad.Zero.from_primal_value(y)
    if u.ndim != 1:
        # batched points: fall back to a python-level map (rare: only vmap over points)
        raise NotImplementedError("JVP of a torch function at a batch of points; vmap over tangents instead")
    return y, torch_jvp_p.bind(u, t, fun=fun)


ad.primitive_jvps[torch_call_p] = _call_jvp


def _linear_jvp(prim):
    def rule(primals, tangents, *, fun):
        u, x = primals
        du, dx = tangents
        if type(du) is not ad.Zero:
            raise NotImplementedError("second derivatives of a torch function are not available through the bridge")
        out = prim.bind(u, x, fun=fun)
        if type(dx) is ad.Zero:
            return out, ad.Zero.from_primal_value(out)
        return out, prim.bind(u, dx, fun=fun)

    return rule


ad.primitive_jvps[torch_jvp_p] = _linear_jvp(torch_jvp_p)
ad.primitive_jvps[torch_vjp_p] = _linear_jvp(torch_vjp_p)


# reverse mode: transposes
def _jvp_transpose(ct, u, t, *, fun):
    if ad.is_undefined_primal(u):
        raise NotImplementedError("the bridge's JVP is linear in the tangent only")
    if type(ct) is ad.Zero:
        return None, ad.Zero(t.aval)
    return None, torch_vjp_p.bind(u, ct, fun=fun)


def _vjp_transpose(ct, u, v, *, fun):
    if ad.is_undefined_primal(u):
        raise NotImplementedError("the bridge's VJP is linear in the cotangent only")
    if type(ct) is ad.Zero:
        return None, ad.Zero(v.aval)
    return None, torch_jvp_p.bind(u, ct, fun=fun)


ad.primitive_transposes[torch_jvp_p] = _jvp_transpose
ad.primitive_transposes[torch_vjp_p] = _vjp_transpose


# vmap: a batch of tangents / cotangents is one host call; a batch of points is evaluated in turn
def _call_batch(args, dims, *, fun):
    (u,), (d,) = args, dims
    u = jnp.moveaxis(u, d, 0)
    return torch_call_p.bind(u, fun=fun), 0


def _linear_batch(prim):
    def rule(args, dims, *, fun):
        u, x = args
        du, dx = dims
        if du is not None:
            # different points per batch element: evaluate one at a time
            u = jnp.moveaxis(u, du, 0)
            x = jnp.moveaxis(x, dx, 0) if dx is not None else jnp.broadcast_to(x, (u.shape[0], *x.shape))
            outs = [prim.bind(u[i], x[i], fun=fun) for i in range(u.shape[0])]
            return jnp.stack(outs), 0
        x = jnp.moveaxis(x, dx, 0)
        return prim.bind(u, x, fun=fun), 0

    return rule


batching.primitive_batchers[torch_call_p] = _call_batch
batching.primitive_batchers[torch_jvp_p] = _linear_batch(torch_jvp_p)
batching.primitive_batchers[torch_vjp_p] = _linear_batch(torch_vjp_p)


def jax_function(fun: TorchFunction) -> Callable:
    """The JAX function ``u (P,) -> f(u) (N,)`` backed by ``fun``, differentiable in forward and
    reverse mode, jit-able and vmap-able over tangents."""

    def f(u):
        u = jnp.asarray(u)
        return torch_call_p.bind(u, fun=fun)

    return f
