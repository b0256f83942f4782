"""The torch <-> JAX bridge serves exact derivatives: its JAX gradient, JVPs, Jacobian (forward and
reverse) and transposed linearisation equal torch autograd's own to 1e-6 in float64, on the real
fit objective (render of a small metaball cloud)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

jax = pytest.importorskip("jax")
pytest.importorskip("optimistix")

from cloudfit.fit import FitOptions, build_model, initial_state, render_scene_target  # noqa: E402
from cloudfit.fit.jax_bridge import TorchFunction, jax_function  # noqa: E402
from cloudfit.fit.losses import Objective, build_levels  # noqa: E402
from cloudfit.fit.params import FitParameters  # noqa: E402
from cloudfit.fit.targets import random_cloud_scene  # noqa: E402

import jax.numpy as jnp  # noqa: E402

TOL = 1e-6


@pytest.fixture(scope="module")
def problem():
    torch.set_num_threads(1)
    target = render_scene_target(random_cloud_scene(5, n_balls=3, size=10, resolution=14), name="bridge")
    opts = FitOptions(dtype="float64", levels=0, iters=[1], max_balls=3)
    model, base, _ = build_model(target, opts)
    state, _, _ = initial_state(target, model, base, opts)
    free = ("centres", "radii", "densities", "g", "albedo", "sun", "exposure", "white_balance")
    model.sun_free = True
    params = FitParameters.for_state(free, state)
    data = build_levels(target.image, target.weight, target.cloud, 0, torch.float64)[0]
    obj = Objective(model, params, state, data, {"l2": 1.0, "log_l2": 0.5}, model.resolution, reg_weight=1e-4,
                    u_prior=params.pack(state))
    u0 = params.pack(state)
    rng = np.random.default_rng(0)
    u = (u0 + 0.05 * torch.as_tensor(rng.standard_normal(u0.shape[0]))).double()
    return obj, u


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def test_bridge_gradient_and_jvp_match_torch(problem):
    obj, u = problem
    P, N = u.numel(), obj.num_residuals()
    tf = TorchFunction(obj.residuals, P, N, dtype=torch.float64)
    f = jax_function(tf)
    u_j = jnp.asarray(u.numpy())

    # torch's own: reverse-mode Jacobian row by row (an independent route from the bridge's double-vjp JVP)
    J = torch.autograd.functional.jacobian(obj.residuals, u.clone()).numpy()
    r = obj.residuals(u.clone()).detach().numpy()
    assert J.shape == (N, P) and np.isfinite(J).all() and np.abs(J).max() > 0

    # value
    assert _rel(f(u_j), r) < 1e-12

    # gradient of 0.5 |r|^2 (reverse mode through the JVP primitive's transpose)
    g = jax.grad(lambda y: 0.5 * jnp.sum(f(y) ** 2))(u_j)
    x = u.clone().requires_grad_(True)
    loss = 0.5 * (obj.residuals(x) ** 2).sum()
    (g_t,) = torch.autograd.grad(loss, x)
    assert _rel(g, g_t.numpy()) < TOL

    # jit'd gradient too
    g2 = jax.jit(jax.grad(lambda y: 0.5 * jnp.sum(f(y) ** 2)))(u_j)
    assert _rel(g2, g_t.numpy()) < TOL

    # forward-mode JVPs with random tangents
    rng = np.random.default_rng(1)
    for _ in range(3):
        t = rng.standard_normal(P)
        _, jt = jax.jvp(f, (u_j,), (jnp.asarray(t),))
        assert _rel(jt, J @ t) < TOL

    # full Jacobians, forward (vmap of the JVP primitive = one batched host call) and reverse
    assert _rel(jax.jacfwd(f)(u_j), J) < TOL
    assert _rel(jax.jacrev(f)(u_j), J) < TOL

    # linearise then transpose (what optimistix BFGS and Dogleg do)
    _, lin = jax.linearize(f, u_j)
    v = rng.standard_normal(N)
    (ct,) = jax.linear_transpose(lin, u_j)(jnp.asarray(v))
    assert _rel(ct, J.T @ v) < TOL
    assert _rel(lin(jnp.asarray(t)), J @ t) < TOL


def test_bridge_adjoint_check(problem):
    """<v, J t> = <J^T v, t> holds on the render objective; a model whose custom backward is not
    differentiable (so double-vjp JVPs would be silently wrong) is refused with a clear error."""
    from cloudfit.fit.jax_bridge import BridgeAdjointError

    obj, u = problem
    tf = TorchFunction(obj.residuals, u.numel(), obj.num_residuals(), dtype=torch.float64)
    assert tf.check_adjoint(u.numpy()) < 1e-9

    class Square(torch.autograd.Function):  # backward computed under no_grad: once differentiable
        @staticmethod
        def forward(ctx, x):
            ctx.save_for_backward(x)
            return x * x

        @staticmethod
        def backward(ctx, g):
            (x,) = ctx.saved_tensors
            with torch.no_grad():
                return 2.0 * x * g

    A = torch.tensor([[1.0, 2.0], [0.5, -1.0], [0.3, 0.7]], dtype=torch.float64)
    bad = TorchFunction(lambda x: Square.apply(A @ x), 2, 3)
    with pytest.raises(BridgeAdjointError, match="double backward"):
        bad.check_adjoint(np.array([0.3, -0.2]))


def test_bridge_cost_scales_with_parameters(problem):
    """A Jacobian costs P torch JVPs (one double-vjp pass each), independent of the pixel count."""
    obj, u = problem
    P, N = u.numel(), obj.num_residuals()
    tf = TorchFunction(obj.residuals, P, N, dtype=torch.float64)
    f = jax_function(tf)
    jax.jacfwd(f)(jnp.asarray(u.numpy()))
    assert tf.stats["jvps"] == P
    assert tf.stats["graphs"] == 1
    assert N > P


def test_optimistix_solvers_through_bridge():
    """LM, Dogleg, Gauss-Newton and BFGS solve a small torch least-squares problem through the bridge."""
    import optimistix as optx

    A = torch.tensor([[1.0, 0.5, 0.0], [0.2, 1.0, 0.3], [0.0, 0.4, 1.0], [0.3, 0.0, 0.7]], dtype=torch.float64)
    truth = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)

    def fn(x):
        return torch.sin(A @ x) - torch.sin(A @ truth)

    tf = TorchFunction(fn, 3, 4)
    f = jax_function(tf)
    for solver in (optx.LevenbergMarquardt(1e-10, 1e-12), optx.Dogleg(1e-10, 1e-12), optx.GaussNewton(1e-10, 1e-12)):
        sol = optx.least_squares(lambda y, a: f(y), solver, jnp.zeros(3), max_steps=100, throw=False)
        assert sol.result == optx.RESULTS.successful
        np.testing.assert_allclose(np.asarray(sol.value), truth.numpy(), atol=1e-7)
    sol = optx.minimise(lambda y, a: 0.5 * jnp.sum(f(y) ** 2), optx.BFGS(1e-10, 1e-12), jnp.zeros(3), max_steps=200,
                        throw=False)
    np.testing.assert_allclose(np.asarray(sol.value), truth.numpy(), atol=1e-6)


def test_bridge_forward_mode_through_the_diffusion_solve():
    """With multiple scattering by the diffusion solve the objective's double backward goes through
    the CG adjoint: it is exact (adjoint identity and JVP vs torch's reverse-mode Jacobian), so the
    least-squares solvers need no fallback."""
    torch.set_num_threads(1)
    target = render_scene_target(random_cloud_scene(5, n_balls=3, size=16, resolution=14, multiple_scattering="diffusion"),
                                 name="bridge-ms")
    opts = FitOptions(dtype="float64", levels=0, iters=[1], max_balls=3)
    model, base, _ = build_model(target, opts)
    assert model.settings.multiple_scattering == "diffusion"
    state, _, _ = initial_state(target, model, base, opts)
    assert state.num_balls > 0
    params = FitParameters.for_state(("centres", "radii", "g", "albedo"), state)
    data = build_levels(target.image, target.weight, target.cloud, 0, torch.float64)[0]
    obj = Objective(model, params, state, data, {"l2": 1.0}, model.resolution, reg_weight=1e-4,
                    u_prior=params.pack(state))
    u = params.pack(state).double()
    tf = TorchFunction(obj.residuals, u.numel(), obj.num_residuals(), dtype=torch.float64)
    # the CG solves to a relative residual of 1e-6, so agreement is at that level, not 1e-12
    assert tf.check_adjoint(u.numpy()) < 1e-5
    J = torch.autograd.functional.jacobian(obj.residuals, u.clone()).numpy()
    t = np.random.default_rng(1).standard_normal(u.numel())
    assert _rel(tf.jacobian(u.numpy()) @ t, J @ t) < 1e-5
    # and the diffusion really is in the Jacobian (else this test could not fail)
    model.settings = type(model.settings)(**{**model.settings.__dict__, "multiple_scattering": "none"})
    J0 = torch.autograd.functional.jacobian(obj.residuals, u.clone()).numpy()
    assert np.abs(J - J0).max() > 0.1 * np.abs(J).max()
