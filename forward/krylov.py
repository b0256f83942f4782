"""Restarted GMRES and a linear solve x = T(x) + b that is differentiable by the adjoint method.

Used by the discrete-ordinates solve (``forward.ordinates``): the source iteration x = T x + b is
solved by GMRES on (I - T) x = b, and gradients come from the adjoint solve (I - T^T) lambda = g with
T's own transpose where the caller gives one (first derivatives), or from autograd through T
(second derivatives)."""

from __future__ import annotations

import contextlib
import math
from contextvars import ContextVar

import torch

# last solutions by key, shape and dtype while a ``warm_starts()`` block is active (else None)
_WARM: ContextVar[dict | None] = ContextVar("cloudfit_warm_starts", default=None)


@contextlib.contextmanager
def warm_starts():
    """Within this block, every ``implicit_linear_solve(..., warm_key=K)`` starts its GMRES solve
    (and its adjoint's) from the last solution of the same key, shape and dtype: a fit's successive
    renders change the cloud a little, so the source iteration needs fewer products. The answers
    differ from a cold start by at most the solve's tolerance; call ``clear_warm_starts()`` where a
    run must be repeatable from that point (the fitter does at every checkpoint, so a resumed fit
    repeats the uninterrupted one exactly)."""
    token = _WARM.set({})
    try:
        yield
    finally:
        _WARM.reset(token)


def clear_warm_starts() -> None:
    """Forget the solutions kept by the active ``warm_starts()`` block (a no-op outside one)."""
    cache = _WARM.get()
    if cache is not None:
        cache.clear()


def _warm_entry(options: dict, role: str, b: torch.Tensor):
    key = options.get("_warm_key")
    cache = _WARM.get()
    if key is None or cache is None:
        return None, None
    k = (key, role, tuple(b.shape), b.dtype, str(b.device))
    return cache, k


class _KrylovBasis:
    """The GMRES basis V as rows of (chunk, N) blocks allocated as needed (never the whole restart
    length up front: on a 96^3 grid one vector is tens of millions of numbers), with the two
    BLAS-2 products that classical Gram-Schmidt needs."""

    def __init__(self, like: torch.Tensor, chunk: int = 8):
        self.like, self.chunk, self.size = like, chunk, 0
        self.blocks: list[torch.Tensor] = []

    def append(self, v: torch.Tensor) -> None:
        if self.size == len(self.blocks) * self.chunk:
            self.blocks.append(self.like.new_empty((self.chunk, self.like.numel())))
        self.blocks[-1][self.size % self.chunk] = v
        self.size += 1

    def __getitem__(self, k: int) -> torch.Tensor:
        return self.blocks[k // self.chunk][k % self.chunk]

    def _rows(self):
        for i, blk in enumerate(self.blocks):
            rows = min(self.chunk, self.size - i * self.chunk)
            if rows > 0:
                yield i * self.chunk, blk[:rows]

    def project(self, w: torch.Tensor) -> torch.Tensor:
        """V w, (size,)."""
        return torch.cat([torch.mv(rows, w) for _, rows in self._rows()])

    def combine(self, h: torch.Tensor) -> torch.Tensor:
        """V^T h, (N,)."""
        out = torch.zeros_like(self.like)
        for start, rows in self._rows():
            out.addmv_(rows.t(), h[start : start + rows.shape[0]])
        return out


def gmres(matvec, b: torch.Tensor, tol: float = 1e-4, restart: int = 30, max_iter: int = 300,
          x0: torch.Tensor | None = None):
    """Restarted GMRES for A x = b (flat tensors; matvec(x) = A x). Returns (x, info) with
    info = dict(iterations, relative_residual, converged, warm).

    ``x0``: an initial guess (a warm start), used when its residual is below |b| (else the solve
    starts from 0, as without one). Products: one per Krylov iteration, one per restart and one
    for a warm start's first residual; a cold start's first residual is b itself, and the
    reported residual is GMRES's own least-squares estimate (no product to re-check it).

    Orthogonalisation: classical Gram-Schmidt done twice (CGS2, "twice is enough": as stable as
    modified Gram-Schmidt and made of two matrix-vector products per pass instead of 2 k vector
    operations; one pass of MGS in float32 lost the basis' orthogonality on a 96^3 grid and GMRES
    stalled at 33 iterations instead of 11)."""
    x = torch.zeros_like(b)
    bnorm = float(b.norm())
    if bnorm == 0.0:
        return x, dict(iterations=0, relative_residual=0.0, converged=True, warm=False)
    total = 0
    rel = 1.0
    r: torch.Tensor | None = b  # the residual of x = 0
    warm = False
    if x0 is not None and bool(torch.isfinite(x0).all()):
        r0 = b - matvec(x0)
        if float(r0.norm()) < bnorm:
            x, r, warm = x0.clone(), r0, True
    while total < max_iter:
        if r is None:
            r = b - matvec(x)
        beta = float(r.norm())
        rel = beta / bnorm
        if rel <= tol:
            break
        m = min(restart, max_iter - total)
        V = _KrylovBasis(b)
        V.append(r / beta)
        H = torch.zeros(m + 1, m, dtype=torch.float64)
        g = torch.zeros(m + 1, dtype=torch.float64)
        g[0] = beta
        cs = torch.zeros(m, dtype=torch.float64)
        sn = torch.zeros(m, dtype=torch.float64)
        k_used = 0
        r = None  # a restart recomputes it
        for k in range(m):
            w = matvec(V[k])
            for _ in range(2):
                h = V.project(w)
                w = w - V.combine(h)
                H[: k + 1, k] += h.to(torch.float64).cpu()
            w_norm = float(w.norm())
            H[k + 1, k] = w_norm
            for j in range(k):  # apply the previous rotations
                t = cs[j] * H[j, k] + sn[j] * H[j + 1, k]
                H[j + 1, k] = -sn[j] * H[j, k] + cs[j] * H[j + 1, k]
                H[j, k] = t
            denom = math.hypot(float(H[k, k]), float(H[k + 1, k]))
            cs[k], sn[k] = (1.0, 0.0) if denom == 0 else (H[k, k] / denom, H[k + 1, k] / denom)
            H[k, k] = cs[k] * H[k, k] + sn[k] * H[k + 1, k]
            H[k + 1, k] = 0.0
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            total += 1
            k_used = k + 1
            rel = abs(float(g[k + 1])) / bnorm
            if rel <= tol or w_norm == 0.0:  # converged, or the Krylov space is exhausted (exact)
                break
            V.append(w / w_norm)
        y = torch.linalg.solve_triangular(H[:k_used, :k_used], g[:k_used, None], upper=True)[:, 0]
        for j in range(k_used):
            x = x + y[j].to(x.dtype) * V[j]
        if rel <= tol:
            break
    return x, dict(iterations=total, relative_residual=rel, converged=rel <= 10 * tol, warm=warm)


class _ImplicitSolve(torch.autograd.Function):
    """x = (I - T)^-1 b for T(x, *params) linear in x; backward by the adjoint solve
    lambda = (I - T^T)^-1 g, grad_b = lambda, grad_params = (dT/dparams)^T lambda.

    First derivatives (``create_graph`` off): T^T is the caller's own transpose where one is given
    (``implicit_linear_solve(..., transpose=...)``), else one retained autograd graph of T walked in
    every iteration, and the adjoint is a plain GMRES solve. Second derivatives (``create_graph`` on: gradgradcheck, a
    JVP by the double-VJP trick): the adjoint is solved through this same Function with the
    operator v -> T^T v (a VJP of T at x = 0, exact since T is linear in x), so lambda is itself
    differentiable in g and the params, and (dT/dparams)^T lambda is taken with ``create_graph``."""

    @staticmethod
    def forward(ctx, b, T, options, *params):
        shape = b.shape
        solver_options = {k: v for k, v in options.items() if not k.startswith("_")}
        cache, key = _warm_entry(options, "solution", b)
        with torch.no_grad():
            x, info = gmres(lambda v: v - T(v.reshape(shape), *params).reshape(-1), b.reshape(-1), **solver_options,
                            x0=cache.get(key) if cache is not None else None)
        if cache is not None:
            cache[key] = x.detach()
        ctx.T, ctx.options, ctx.shape = T, options, shape
        out = x.reshape(shape)
        ctx.save_for_backward(out, *params)  # the output itself: in a double backward x carries its graph
        options.setdefault("_info", []).append(info)
        return out

    @staticmethod
    def backward(ctx, grad_x):
        x, *params = ctx.saved_tensors
        shape = ctx.shape
        opts = {k: v for k, v in ctx.options.items() if not k.startswith("_")}
        if torch.is_grad_enabled():
            return _ImplicitSolve._differentiable_backward(ctx.T, opts, shape, x, params, grad_x, ctx.needs_input_grad)
        explicit = ctx.options.get("_transpose")
        wanted_any = any(p.requires_grad for p in params)
        with torch.enable_grad():
            xd = x.detach().requires_grad_(explicit is None)
            pd = [p.detach().requires_grad_(p.requires_grad) for p in params]
            y = ctx.T(xd, *pd) if explicit is None or wanted_any else None

            def transpose(v):
                if explicit is not None:  # the operator's own transpose: no graph walk per iteration
                    with torch.no_grad():
                        return explicit(v.reshape(shape), *[p.detach() for p in pd]).reshape(-1)
                assert y is not None  # built whenever no explicit transpose is given
                (gv,) = torch.autograd.grad(y, xd, v.reshape(shape), retain_graph=True)
                return gv.reshape(-1)

            cache, key = _warm_entry(ctx.options, "adjoint", grad_x)
            lam, _ = gmres(lambda v: v - transpose(v), grad_x.reshape(-1).contiguous(), **opts,
                           x0=cache.get(key) if cache is not None else None)
            if cache is not None:
                cache[key] = lam.detach()
            lam = lam.reshape(shape)
            wanted = [p for p in pd if p.requires_grad]
            grads = torch.autograd.grad(y, wanted, lam, allow_unused=True) if wanted and y is not None else []
        it = iter(grads)
        out = [next(it) if p.requires_grad else None for p in pd]
        return (lam, None, None, *out)

    @staticmethod
    def _differentiable_backward(T, opts, shape, x, params, grad_x, needs):
        def transposed(v, *p):  # T^T v: linear in v, differentiable in v and p when grad mode is on
            keep_graph = torch.is_grad_enabled()  # off inside the adjoint's GMRES: no graph per iteration
            with torch.enable_grad():
                z = torch.zeros(shape, dtype=v.dtype, device=v.device, requires_grad=True)
                (gv,) = torch.autograd.grad(T(z, *p), z, v, create_graph=keep_graph)
            return gv

        lam = _ImplicitSolve.apply(grad_x.contiguous(), transposed, dict(opts), *params)
        # the partial derivative in the params at fixed x: x itself depends on the params (through
        # this Function), so differentiate with respect to aliases of the params that x was not
        # computed from; the aliases keep the params' graph for the next derivative
        alias = [p.view_as(p) for p in params]
        wanted = [a for a, need in zip(alias, needs[3:], strict=True) if need]
        grads = torch.autograd.grad(T(x, *alias), wanted, lam, create_graph=True, allow_unused=True) if wanted else []
        it = iter(grads)
        out = [next(it) if need else None for need in needs[3:]]
        return (lam, None, None, *out)


def implicit_linear_solve(T, b: torch.Tensor, params: tuple, transpose=None, warm_key: str | None = None,
                          **options) -> tuple[torch.Tensor, dict]:
    """Solve x = T(x, *params) + b (GMRES), differentiable in b and params by the adjoint.

    ``warm_key``: inside a ``warm_starts()`` block, start from the last solution of this key (and the
    adjoint from the last adjoint), see there.

    ``transpose(v, *params)``, when given, is T's exact transpose in x (T^T v); the adjoint solve
    then uses it instead of walking a retained autograd graph of T in every iteration (first
    derivatives only: a double backward still differentiates through T)."""
    opts = dict(options)
    if transpose is not None:
        opts["_transpose"] = transpose
    if warm_key is not None:
        opts["_warm_key"] = warm_key
    x = _ImplicitSolve.apply(b, T, opts, *params)
    return x, (opts.get("_info") or [{}])[-1]
