"""The torch <-> JAX bridge serves exact derivatives: its JAX gradient, JVPs, Jacobian (forward and
reverse) and transposed linearisation equal torch autograd's own to 1e-6 in float64, on the real
fit objective (render of a small metaball cloud). It uses public JAX APIs only, leaves JAX's x64
setting as it found it, and turns exceptions raised inside its callbacks into a status and a
solver error instead of a JAX crash."""

from __future__ import annotations

import numpy as np
import pytest
import torch

jax = pytest.importorskip("jax")
pytest.importorskip("optimistix")

import jax.numpy as jnp  # noqa: E402

from cloudfit.fit import FitOptions, build_model, initial_state, render_scene_target  # noqa: E402
from cloudfit.fit.jax_bridge import TorchFunction, jax_function, x64  # noqa: E402
from cloudfit.fit.losses import Objective, build_levels  # noqa: E402
from cloudfit.fit.params import FitParameters  # noqa: E402
from cloudfit.fit.targets import random_cloud_scene  # noqa: E402

TOL = 1e-6


@pytest.fixture
def x64_on():
    with x64():
        yield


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


def test_bridge_gradient_and_jvp_match_torch(problem, x64_on):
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

    # reverse-only mode (custom_vjp, BFGS): the gradient of the scalar loss is one torch VJP
    tl = TorchFunction(lambda y: 0.5 * (obj.residuals(y) ** 2).sum().reshape(1), P, 1)
    fl = jax_function(tl, mode="vjp")
    gl = jax.jit(jax.grad(lambda y: fl(y)[0]))(u_j)
    assert _rel(gl, g_t.numpy()) < TOL
    assert tl.stats["jvps"] == 0 and tl.stats["vjps"] == 1
    assert tf.errors == [] and tl.errors == []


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


def test_bridge_cost_scales_with_parameters(problem, x64_on):
    """A Jacobian costs P torch JVPs (one double-vjp pass each), independent of the pixel count."""
    obj, u = problem
    P, N = u.numel(), obj.num_residuals()
    tf = TorchFunction(obj.residuals, P, N, dtype=torch.float64)
    f = jax_function(tf)
    jax.jacfwd(f)(jnp.asarray(u.numpy()))
    assert tf.stats["jvps"] == P
    assert tf.stats["graphs"] == 1
    assert N > P


def test_optimistix_solvers_through_bridge(x64_on):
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
    # BFGS on the forward-mode function (gradient by JAX's transpose of J @ t) ...
    sol = optx.minimise(lambda y, a: 0.5 * jnp.sum(f(y) ** 2), optx.BFGS(1e-10, 1e-12), jnp.zeros(3), max_steps=200,
                        throw=False)
    np.testing.assert_allclose(np.asarray(sol.value), truth.numpy(), atol=1e-6)
    # ... and on the reverse-only scalar loss (custom_vjp), with the status as aux
    tl = TorchFunction(lambda x: 0.5 * (fn(x) ** 2).sum().reshape(1), 3, 1)
    fl = jax_function(tl, mode="vjp", with_status=True)

    def loss(y, a):
        out, status = fl(y)
        return out[0], status.astype(y.dtype)

    sol = optx.minimise(loss, optx.BFGS(1e-10, 1e-12), jnp.zeros(3), has_aux=True, max_steps=200, throw=False)
    np.testing.assert_allclose(np.asarray(sol.value), truth.numpy(), atol=1e-6)
    assert float(sol.aux) == 0.0 and tl.errors == []
    tl.check_status(0)


def _tiny_objective(fail_after=None, fail_in_graph=False):
    """A 3-parameter, 4-residual least-squares objective with the fit objective's interface; it
    raises RuntimeError("boom ...") from the (fail_after + 1)-th evaluation on, or whenever a graph
    is built (``fail_in_graph``: the value works, the Jacobian does not)."""
    from types import SimpleNamespace

    A = torch.tensor([[1.0, 0.5, 0.0], [0.2, 1.0, 0.3], [0.0, 0.4, 1.0], [0.3, 0.0, 0.7]], dtype=torch.float64)
    truth = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    calls = {"n": 0}

    def residuals(x):
        calls["n"] += 1
        if fail_after is not None and calls["n"] > fail_after:
            raise RuntimeError(f"boom at evaluation {calls['n']}")
        if fail_in_graph and x.requires_grad:
            raise RuntimeError("boom in the graph")
        return torch.sin(A @ x) - torch.sin(A @ truth)

    obj = SimpleNamespace(residuals=residuals, num_residuals=lambda: 4,
                          loss=lambda x: (residuals(x) ** 2).sum())
    return obj, truth, SimpleNamespace(rtol=1e-10, atol=1e-12)


def test_bridge_uses_public_jax_only_and_keeps_x64_as_it_was():
    """No private or internal JAX modules; importing the bridge and solvers does not flip x64, and a
    solve runs in float64 (it reaches the solution to 1e-9) yet leaves the setting as it was."""
    import pathlib
    import subprocess
    import sys

    from cloudfit.fit import jax_bridge
    from cloudfit.fit.jax_solvers import make_jax_solver

    src = pathlib.Path(jax_bridge.__file__).read_text()
    for private in ("jax.interpreters", "jax.core", "jax._src", "jax.extend", "jax.config.update"):
        assert private not in src, private
    code = ("import jax; before = bool(jax.config.jax_enable_x64); "
            "import cloudfit.fit.jax_bridge, cloudfit.fit.jax_solvers; "
            "assert bool(jax.config.jax_enable_x64) == before == False, jax.config.jax_enable_x64")
    root = pathlib.Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, timeout=120)

    before = bool(jax.config.jax_enable_x64)
    for name in ("lm", "bfgs"):
        obj, truth, opts = _tiny_objective()
        solver = make_jax_solver(name, obj, torch.zeros(3, dtype=torch.float64), opts, 100)
        assert bool(jax.config.jax_enable_x64) == before
        for _ in range(100):
            _, done = solver.step()
            assert bool(jax.config.jax_enable_x64) == before
            if done:
                break
        assert done and solver.result_name == "successful", solver.message
        assert solver.y.dtype == jnp.float64
        np.testing.assert_allclose(solver.u.numpy(), truth.numpy(), atol=1e-7 if name == "lm" else 1e-6)
        # a checkpoint round trip keeps the float64 state
        solver.load_state_dict(solver.state_dict())
        assert solver.y.dtype == jnp.float64 and bool(jax.config.jax_enable_x64) == before
    with x64():
        assert jax.config.jax_enable_x64
    assert bool(jax.config.jax_enable_x64) == before


@pytest.mark.parametrize("mode", ["jvp", "vjp"])
def test_exception_inside_a_callback_becomes_a_status(mode, x64_on):
    """An objective that raises inside a callback gives NaN outputs, a status flag and the original
    message in the function's own error record, never an exception through JAX."""
    from cloudfit.fit.jax_bridge import STATUS_JACOBIAN_FAILED, STATUS_OK, STATUS_VALUE_FAILED, BridgeCallbackError

    obj, _, _ = _tiny_objective(fail_after=0)
    tf = TorchFunction(obj.residuals, 3, 4)
    f = jax.jit(jax_function(tf, mode=mode, with_status=True))
    y, status = f(jnp.full(3, 0.1))
    assert np.isnan(np.asarray(y)).all() and int(status) == STATUS_VALUE_FAILED
    assert tf.errors and "RuntimeError: boom" in tf.errors[0]
    with pytest.raises(BridgeCallbackError, match="boom at evaluation"):
        tf.check_status(status)
    assert tf.errors == []  # cleared by check_status

    obj, _, _ = _tiny_objective(fail_in_graph=True)
    tf = TorchFunction(obj.residuals, 3, 4)
    f = jax_function(tf, mode=mode, with_status=True)
    y, status = jax.jit(f)(jnp.full(3, 0.1))
    assert np.isfinite(np.asarray(y)).all() and int(status) == STATUS_OK  # the value needs no graph
    if mode == "jvp":
        (y, status), (dy, _) = jax.jvp(f, (jnp.full(3, 0.1),), (jnp.ones(3),))
        assert int(status) == STATUS_JACOBIAN_FAILED and np.isnan(np.asarray(dy)).all()
        assert np.isfinite(np.asarray(y)).all()
    else:
        g = jax.grad(lambda u: jnp.sum(f(u)[0]))(jnp.full(3, 0.1))  # the VJP's failure: NaN + record
        assert np.isnan(np.asarray(g)).all()
    with pytest.raises(BridgeCallbackError, match="boom in the graph"):
        tf.check_status(status)


@pytest.mark.parametrize("name", ["lm", "dogleg", "bfgs"])
def test_objective_raising_inside_a_solve_gives_a_solver_error(name):
    """The solver's step ends with a NaN loss and a "solver error" message carrying the original
    exception (the fit loop reports FitStatus.solver_error), not a JAX crash; the last finite
    iterate is kept."""
    from cloudfit.fit.jax_solvers import make_jax_solver

    before = bool(jax.config.jax_enable_x64)
    obj, _, opts = _tiny_objective(fail_after=6)
    solver = make_jax_solver(name, obj, torch.zeros(3, dtype=torch.float64), opts, 50)
    losses = []
    for _ in range(50):
        loss, done = solver.step()
        losses.append(loss)
        if done or not np.isfinite(loss):
            break
    assert not np.isfinite(losses[-1]), losses
    assert solver.message.startswith("solver error: ") and "RuntimeError: boom at evaluation" in solver.message
    assert solver.result_name == "error"
    assert torch.isfinite(solver.last_finite_u).all()
    assert bool(jax.config.jax_enable_x64) == before


def test_fit_reports_a_callback_error_as_solver_error(monkeypatch):
    """Through the fit loop: the objective raising inside the LM's callbacks ends the fit with
    FitStatus.solver_error and the original message."""
    from cloudfit.fit import FitStatus, fit
    from cloudfit.fit.losses import Objective as Obj

    torch.set_num_threads(1)
    target = render_scene_target(random_cloud_scene(2, n_balls=2, size=16, resolution=12), name="bridge-err")
    orig = Obj.residuals
    graphs = {"n": 0}

    def residuals(self, u):
        if u.requires_grad:  # a graph: the first (the adjoint check at the start point) works, later ones
            graphs["n"] += 1  # (the Jacobians inside the LM's callbacks at new points) raise
            if graphs["n"] > 1:
                raise RuntimeError("boom from the objective")
        return orig(self, u)

    monkeypatch.setattr(Obj, "residuals", residuals)
    opts = FitOptions(levels=0, iters=[3], solver="lm", final_solver="lm", max_balls=3, uncertainty=False,
                      prune=False, grow=False, model="scene")
    res = fit(target, opts, progress=False)
    assert graphs["n"] > 1
    assert res.status is FitStatus.solver_error, (res.status, res.message)
    assert "boom from the objective" in res.message


def test_bridge_forward_mode_through_the_diffusion_solve():
    """With multiple scattering by the diffusion solve the objective's double backward goes through
    the CG adjoint: it is exact (adjoint identity and JVP vs torch's reverse-mode Jacobian), so the
    least-squares solvers need no fallback."""
    torch.set_num_threads(1)
    target = render_scene_target(random_cloud_scene(5, n_balls=3, size=16, resolution=14, multiple_scattering="diffusion"),
                                 name="bridge-ms")
    opts = FitOptions(dtype="float64", levels=0, iters=[1], max_balls=3, ms_method="diffusion")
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
