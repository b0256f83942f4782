"""Restarted GMRES and a linear solve x = T(x) + b that is differentiable by the adjoint method.

Used by the discrete-ordinates solve (``forward.ordinates``): the source iteration x = T x + b is
solved by GMRES on (I - T) x = b, and gradients come from the adjoint solve (I - T^T) lambda = g with
T's own transpose where the caller gives one (first derivatives), or from autograd through T
(second derivatives)."""

from __future__ import annotations

import math

import torch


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


def gmres(matvec, b: torch.Tensor, tol: float = 1e-4, restart: int = 30, max_iter: int = 300):
    """Restarted GMRES for A x = b (flat tensors; matvec(x) = A x). Returns (x, info) with
    info = dict(iterations, relative_residual, converged).

    Orthogonalisation: classical Gram-Schmidt done twice (CGS2, "twice is enough": as stable as
    modified Gram-Schmidt and made of two matrix-vector products per pass instead of 2 k vector
    operations; one pass of MGS in float32 lost the basis' orthogonality on a 96^3 grid and GMRES
    stalled at 33 iterations instead of 11)."""
    x = torch.zeros_like(b)
    bnorm = float(b.norm())
    if bnorm == 0.0:
        return x, dict(iterations=0, relative_residual=0.0, converged=True)
    total = 0
    rel = 1.0
    while total < max_iter:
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
    final = float((b - matvec(x)).norm()) / bnorm
    return x, dict(iterations=total, relative_residual=final, converged=final <= 10 * tol)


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
        with torch.no_grad():
            x, info = gmres(lambda v: v - T(v.reshape(shape), *params).reshape(-1), b.reshape(-1), **solver_options)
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

            lam, _ = gmres(lambda v: v - transpose(v), grad_x.reshape(-1).contiguous(), **opts)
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


def implicit_linear_solve(T, b: torch.Tensor, params: tuple, transpose=None, **options) -> tuple[torch.Tensor, dict]:
    """Solve x = T(x, *params) + b (GMRES), differentiable in b and params by the adjoint.

    ``transpose(v, *params)``, when given, is T's exact transpose in x (T^T v); the adjoint solve
    then uses it instead of walking a retained autograd graph of T in every iteration (first
    derivatives only: a double backward still differentiates through T)."""
    opts = dict(options)
    if transpose is not None:
        opts["_transpose"] = transpose
    x = _ImplicitSolve.apply(b, T, opts, *params)
    return x, (opts.get("_info") or [{}])[-1]
