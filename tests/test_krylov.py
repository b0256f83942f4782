"""GMRES warm starts (``forward.krylov``): the same solution from a good or a bad initial guess,
fewer products from a good one, and the fitter's cache of solutions by key."""

import torch

from forward.krylov import clear_warm_starts, gmres, implicit_linear_solve, warm_starts

D = torch.float64


def _system(seed: int = 3, size: int = 40, strength: float = 0.9):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(size, size, generator=g, dtype=D)
    A = strength * A / torch.linalg.matrix_norm(A, 2)  # spectral norm 0.9: a slowly converging source iteration
    b = torch.randn(size, generator=g, dtype=D)
    exact = torch.linalg.solve(torch.eye(size, dtype=D) - A, b)
    return A, b, exact


def _counting(A):
    calls = [0]

    def matvec(v):
        calls[0] += 1
        return v - A @ v

    return matvec, calls


def test_cold_start_needs_one_product_per_iteration():
    A, b, exact = _system()
    matvec, calls = _counting(A)
    x, info = gmres(matvec, b, tol=1e-10, restart=60, max_iter=200)
    torch.testing.assert_close(x, exact, atol=1e-8, rtol=0)
    assert info["converged"] and not info["warm"]
    assert calls[0] == info["iterations"]  # no product for x = 0's residual, none to re-check the end
    # the reported residual is GMRES's own estimate: check it against the true one
    true_rel = float((b - (x - A @ x)).norm() / b.norm())
    assert abs(true_rel - info["relative_residual"]) < 1e-11


def test_warm_start_from_a_nearby_solution_converges_in_fewer_products():
    A, b, exact = _system()
    b2 = b + 0.01 * torch.randn(b.shape, generator=torch.Generator().manual_seed(9), dtype=D)
    exact2 = torch.linalg.solve(torch.eye(b.numel(), dtype=D) - A, b2)
    matvec, calls = _counting(A)
    _, cold = gmres(matvec, b2, tol=1e-8, restart=60, max_iter=200)
    cold_calls = calls[0]
    calls[0] = 0
    x, warm = gmres(matvec, b2, tol=1e-8, restart=60, max_iter=200, x0=exact)
    assert warm["warm"] and warm["converged"]
    torch.testing.assert_close(x, exact2, atol=1e-6, rtol=0)
    assert calls[0] < cold_calls, (calls[0], cold_calls)


def test_a_guess_worse_than_zero_or_not_finite_is_ignored():
    A, b, exact = _system()
    for bad in (-10 * exact, torch.full_like(b, float("nan"))):
        x, info = gmres(lambda v: v - A @ v, b, tol=1e-10, restart=60, max_iter=200, x0=bad)
        assert not info["warm"]
        torch.testing.assert_close(x, exact, atol=1e-8, rtol=0)


def test_implicit_solve_reuses_its_key_only_inside_a_warm_starts_block():
    A, b, exact = _system()
    Ap = A.clone().requires_grad_()

    def T(v, M):
        return M @ v

    def solve(rhs, key="k"):
        return implicit_linear_solve(T, rhs, (Ap,), tol=1e-9, restart=60, max_iter=200, warm_key=key)

    x, info = solve(b)
    assert not info["warm"]
    x, info = solve(b)  # outside a block nothing is kept
    assert not info["warm"]
    with warm_starts():
        x1, i1 = solve(b)
        (x1 ** 2).sum().backward()
        grad_cold = Ap.grad.clone()
        Ap.grad = None
        x2, i2 = solve(b)
        (x2 ** 2).sum().backward()  # the adjoint starts from the last adjoint too
        assert not i1["warm"] and i2["warm"] and i2["iterations"] < i1["iterations"]
        torch.testing.assert_close(x2, x1, atol=1e-7, rtol=0)
        torch.testing.assert_close(Ap.grad, grad_cold, atol=1e-6, rtol=1e-6)
        _, other = solve(b, key="another")
        assert not other["warm"]
        clear_warm_starts()
        _, i3 = solve(b)
        assert not i3["warm"]
    # gradients from a warm start agree with finite differences of the cold solve
    E = torch.randn(A.shape, generator=torch.Generator().manual_seed(5), dtype=D)
    with warm_starts():
        solve(b)
        Ap.grad = None
        (solve(b)[0] ** 2).sum().backward()
        analytic = float((Ap.grad * E).sum())
    eps = 1e-6

    def value(M):
        return float((torch.linalg.solve(torch.eye(b.numel(), dtype=D) - M, b) ** 2).sum())

    fd = (value(A + eps * E) - value(A - eps * E)) / (2 * eps)
    assert abs(analytic - fd) < 1e-5 * max(1.0, abs(fd)), (analytic, fd)
