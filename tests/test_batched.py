"""The shared-step, batch-last solve against per-member solves and finite differences."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit

import phadapt
from phadapt import ClassicalRK4, SolverOptions
from phadapt._sim import solve_batch

T1 = 4.0
TS = jnp.linspace(0.0, T1, 5)
ADJOINT = diffrax.RecursiveCheckpointAdjoint()
TIGHT = phadapt.solver_options("simulate", rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def case(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    rng = np.random.default_rng(3)
    q0 = np.asarray(trajectory.derivatives(0.0)[0]) + rng.uniform(-0.5, 0.5, (3, 2))
    p0 = rng.uniform(-0.3, 0.3, (3, 2))
    thetas = np.asarray(system.real) * (1 + rng.uniform(-0.2, 0.2, (3, 4)))
    x0s = jnp.stack(
        [phadapt.initial_state(system, controller, q, p) for q, p in zip(q0, p0, strict=True)]
    )
    return system, controller, q0, p0, jnp.asarray(thetas), x0s


def _pid(rtol, atol):
    return diffrax.PIDController(rtol=rtol, atol=atol)


def _batch(case, solver, stepsize_controller, dt0, max_steps=20_000, x0s=None):
    system, controller, _, _, thetas, x0 = case
    x0s = x0 if x0s is None else x0s
    options = SolverOptions(solver, stepsize_controller, jnp.asarray(dt0), max_steps, ADJOINT)
    return solve_batch(system, controller, x0s, TS, thetas, options=options)


@pytest.mark.slow
def test_equals_loop_of_simulate_at_tight_tolerance(case):
    system, controller, q0, p0, thetas, _ = case
    sol = eqx.filter_jit(_batch)(case, diffrax.Tsit5(), _pid(1e-10, 1e-12), 0.01)
    assert sol.q.shape == (3, TS.shape[0], 2)
    np.testing.assert_array_equal(sol.status, 0)
    for i in range(3):
        ref = phadapt.simulate(
            system.with_real(thetas[i]), controller, q0=q0[i], p0=p0[i], ts=TS,
            options=TIGHT,
        )  # fmt: skip
        for name in ("q", "p", "zhat", "ise", "ybar_l2_squared", "control_effort"):
            np.testing.assert_allclose(
                getattr(sol, name)[i], getattr(ref, name), rtol=1e-8, atol=1e-8, err_msg=name
            )
        np.testing.assert_allclose(sol.lyapunov[i], ref.lyapunov, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(sol.lambda_min[i], ref.lambda_min, rtol=1e-13)
    # Eq. (38): dH/dt = -ybar^T (D + Kd) ybar holds pointwise, to rounding.
    assert float(jnp.max(jnp.abs(sol.energy_residual))) < 1e-10


def test_vmapped_solve_agrees_within_tolerance(case):
    system, controller, _, _, thetas, x0s = case
    pid = _pid(1e-6, 1e-8)

    def per_member(x0, theta):
        options = SolverOptions(diffrax.Tsit5(), pid, jnp.asarray(0.01), 20_000, ADJOINT)
        return phadapt.solve(system.with_real(theta), controller, x0, TS, options=options)

    ref = check_jit(jax.vmap(per_member))(x0s, thetas)
    sol = eqx.filter_jit(_batch)(case, diffrax.Tsit5(), pid, 0.01)
    for name in ("q", "p", "zhat"):
        np.testing.assert_allclose(getattr(sol, name), getattr(ref, name), rtol=0, atol=5e-5)
    # The shared step follows the worst member: never fewer steps than any member needs.
    assert int(sol.num_steps[0]) >= int(jnp.max(ref.num_steps))
    np.testing.assert_array_equal(sol.num_steps, sol.num_steps[0])


@pytest.mark.slow
def test_a_diverging_member_does_not_stall_the_shared_step(case):
    """Member 1 starts NaN: the adaptive shared step ignores it and the others are
    solved as they would be on their own."""
    system, controller, q0, p0, thetas, x0s = case
    bad = x0s.at[1, 0].set(jnp.nan)
    sol = eqx.filter_jit(_batch)(case, diffrax.Tsit5(), _pid(1e-10, 1e-12), 0.01, x0s=bad)
    np.testing.assert_array_equal(sol.status, [0, phadapt.Status.NON_FINITE, 0])
    for i in (0, 2):
        ref = phadapt.simulate(
            system.with_real(thetas[i]), controller, q0=q0[i], p0=p0[i], ts=TS,
            options=TIGHT,
        )  # fmt: skip
        np.testing.assert_allclose(sol.q[i], ref.q, rtol=1e-8, atol=1e-8)


@pytest.mark.slow
def test_fixed_step_rk4_and_per_member_status(case):
    system, controller, q0, p0, thetas, x0s = case
    bad = x0s.at[1, 0].set(jnp.nan)
    step = diffrax.ConstantStepSize()
    rk4 = eqx.filter_jit(_batch)
    sol, coarse = (rk4(case, ClassicalRK4(), step, h, x0s=bad) for h in (1.0 / 64, 1.0 / 32))
    # A non-finite member marks only itself; the others are RK4 at h = 1/64.
    np.testing.assert_array_equal(sol.status, [0, phadapt.Status.NON_FINITE, 0])
    assert int(sol.num_steps[0]) == round(T1 * 64)
    for i in (0, 2):
        ref = phadapt.simulate(
            system.with_real(thetas[i]), controller, q0=q0[i], p0=p0[i], ts=TS,
            options=TIGHT,
        )  # fmt: skip
        err = float(jnp.max(jnp.abs(sol.zhat[i] - ref.zhat)))
        assert err < 3e-6
        np.testing.assert_allclose(sol.q[i], ref.q, rtol=0, atol=1e-6)
        # Fourth order: halving the step divides the error by ~16.
        assert 10 < float(jnp.max(jnp.abs(coarse.zhat[i] - ref.zhat))) / err < 24
    # A failure of the shared solve marks every member.
    short = eqx.filter_jit(_batch)(case, diffrax.Tsit5(), _pid(1e-6, 1e-8), 0.01, 5)
    np.testing.assert_array_equal(short.status, phadapt.Status.MAX_STEPS_REACHED)


@pytest.mark.slow
def test_gradient_matches_central_differences(case):
    system, controller, _, _, thetas, x0s = case
    pid = _pid(1e-10, 1e-12)

    def cost(kp00):
        gains = eqx.tree_at(
            lambda g: g.kp, controller.gains, controller.gains.kp.at[0, 0].set(kp00)
        )
        ctrl = eqx.tree_at(lambda c: c.gains, controller, gains)
        options = SolverOptions(diffrax.Tsit5(), pid, jnp.asarray(0.01), 20_000, ADJOINT)
        sol = solve_batch(system, ctrl, x0s, TS, thetas, options=options)
        return jnp.mean(sol.ise[:, -1] + 0.1 * sol.control_effort[:, -1] * 1e-3)

    kp00 = controller.gains.kp[0, 0]
    grad = check_jit(jax.grad(cost))(kp00)
    eps = 1e-4 * kp00
    f = check_jit(cost)
    fd = (f(kp00 + eps) - f(kp00 - eps)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-4)
    assert abs(float(grad)) > 1e-6


def test_monte_carlo_shared_step_agrees_with_per_member(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    options = phadapt.solver_options(rtol=1e-8, atol=1e-10)

    def run(batching):
        return phadapt.monte_carlo(
            system, controller, 4, t1=T1, num_save=5, options=options, chunk=4,
            progress=False, batching=batching,
        )  # fmt: skip

    ref, shared = run("per-member"), run("shared-step")
    assert shared.info["batching"] == "shared-step"
    np.testing.assert_array_equal(shared.status, 0)
    np.testing.assert_array_equal(shared.q0, ref.q0)
    for name in ("qbar_final", "ise", "control_effort", "estimates_final", "qbar_max"):
        np.testing.assert_allclose(
            getattr(shared, name), getattr(ref, name), rtol=1e-6, atol=1e-7, err_msg=name
        )
    with pytest.raises(ValueError, match="batching"):
        run("shared")
