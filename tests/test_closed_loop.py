"""The closed loop against scipy, the energy balance (38), the exact-model case, and a
failed solve named by its cause."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import closed_loop_rhs_2r
from scipy.integrate import solve_ivp

import phadapt


@pytest.mark.parametrize("adaptive", [True, False])
def test_matches_scipy_hand_written_rhs(paper, adaptive):
    system, gains, trajectory = paper
    law = phadapt.AdaptivePH if adaptive else phadapt.NominalTracking
    controller = law(system, trajectory, gains)
    q0, p0 = np.array([0.2, -0.3]), np.array([0.1, 0.4])
    ts = np.linspace(0.0, 10.0, 51)
    options = phadapt.solver_options("simulate", rtol=1e-11, atol=1e-13)
    sol = phadapt.simulate(system, controller, q0=q0, p0=p0, ts=ts, options=options)
    args = tuple(
        np.asarray(a) for a in (system.nominal, system.real, gains.kp, gains.kd, gains.ka)
    )
    ref = solve_ivp(
        closed_loop_rhs_2r,
        (0.0, 10.0),
        np.concatenate([q0, p0, np.zeros(4)]),
        method="DOP853",
        t_eval=ts,
        rtol=1e-12,
        atol=1e-13,
        args=(*args, adaptive),
    )
    assert ref.success
    np.testing.assert_allclose(sol.q, ref.y[:2].T, atol=1e-8)
    np.testing.assert_allclose(sol.p, ref.y[2:4].T, atol=1e-8)
    np.testing.assert_allclose(sol.zhat, ref.y[4:8].T, atol=1e-8)


def test_energy_balance_eq38(paper):
    """dH/dt = -ybar^T (D + Kd) ybar pointwise, and H(0) - H(T) = int of the dissipation."""
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    sol = phadapt.simulate(system, controller, q0=[0.4, -0.2], p0=[0.3, 0.0], t1=20.0)
    scale = float(np.max(sol.dissipation))
    assert scale > 1.0
    assert np.max(np.abs(sol.energy_residual)) <= 1e-8 * scale
    # D + Kd = 11 I for the paper's case, so the dissipated energy is 11 * int ||ybar||^2.
    dissipated = 11.0 * float(sol.ybar_l2_squared[-1])
    assert float(sol.lyapunov[0] - sol.lyapunov[-1]) == pytest.approx(dissipated, rel=1e-6)
    assert np.all(np.diff(np.asarray(sol.lyapunov)) <= 1e-12)


def test_energy_balance_with_gravity():
    """A pendulum of unknown mass and friction: rho = dV/dq enters (30) and (31)."""
    system = pendulum()
    gains = phadapt.Gains.diagonal([5.0], [2.0], [1.0, 1.0])
    controller = phadapt.AdaptivePH(system, phadapt.Sinusoid([0.5], [1.3]), gains)
    sol = phadapt.simulate(system, controller, q0=[0.5], t1=15.0)
    assert np.max(np.abs(sol.energy_residual)) <= 1e-8 * float(np.max(sol.dissipation))


def pendulum():
    import jax.numpy as jnp

    return phadapt.MechanicalSystem(
        mass_matrix=lambda q, th: jnp.reshape(th["m"] * th["l"] ** 2, (1, 1)),
        potential=lambda q, th: th["m"] * 9.81 * th["l"] * (1 - jnp.cos(q[0])),
        damping=lambda q, qdot, th: jnp.reshape(th["c"], (1, 1)),
        dof=1,
        uncertain={"m": (0.8, 1.0), "c": (0.0, 0.3)},
        constants={"l": 0.5},
    )


def test_exact_parameters_on_trajectory_stay_put(paper):
    """With nominal = real and a start on q_d, qbar and zhat stay zero."""
    system, gains, trajectory = paper
    exact = system.with_nominal(system.real)
    controller = phadapt.AdaptivePH(exact, trajectory, gains)
    p0 = exact.mass(trajectory(0.0), exact.real) @ trajectory.derivatives(0.0)[1]
    sol = phadapt.simulate(exact, controller, p0=p0, t1=20.0)
    assert np.max(np.abs(sol.qbar)) < 1e-9
    assert np.max(np.abs(sol.zhat)) < 1e-9


def test_exact_parameters_error_goes_to_zero(paper):
    system, gains, trajectory = paper
    exact = system.with_nominal(system.real)
    sol = phadapt.simulate(
        exact, phadapt.NominalTracking(exact, trajectory, gains), q0=[0.5, -0.5], t1=20.0
    )
    assert np.max(np.abs(sol.qbar[-1])) < 1e-6
    assert np.max(np.abs(sol.energy_residual)) <= 1e-8 * float(np.max(sol.dissipation))


def test_paper_reproduction(paper):
    """Sec. IV: bounded, non-vanishing errors without adaptation (Fig. 2); with
    adaptation the error and estimation error vanish (Fig. 3-4)."""
    system, gains, trajectory = paper
    nominal = phadapt.simulate(system, phadapt.NominalTracking(system, trajectory, gains))
    qbar = np.abs(np.asarray(nominal.qbar))
    late = np.asarray(nominal.ts) > 30.0
    assert qbar.max() < 1.0
    assert qbar[late].max() > 0.05
    adaptive = phadapt.simulate(system, phadapt.AdaptivePH(system, trajectory, gains))
    assert np.max(np.abs(adaptive.qbar[-1])) < 1e-3
    np.testing.assert_allclose(adaptive.estimates[-1], system.real, atol=0.02)
    assert float(adaptive.ybar_l2_squared[-1]) <= float(adaptive.l2_bound)


def test_new_gains_and_states_do_not_retrace(paper):
    import equinox as eqx

    from phadapt._sim._solve import _traced_solve

    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    phadapt.simulate(system, controller, t1=5.0, num_save=11)
    before = eqx.debug.get_num_traces(_traced_solve)
    other = phadapt.AdaptivePH(
        system, trajectory, phadapt.Gains.diagonal([30.0, 15.0], [8.0, 12.0], [1.0, 2.0, 3, 4])
    )
    phadapt.simulate(
        system.with_real([1.1, 0.9, 0.5, 2.0]), other, q0=[0.1, 0.2], t1=7.0, num_save=11
    )
    assert eqx.debug.get_num_traces(_traced_solve) == before


def test_failed_solve_reports_status(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    options = phadapt.solver_options("simulate", max_steps=5)
    sol = phadapt.simulate(system, controller, options=options, throw=False)
    assert int(sol.status) == phadapt.Status.MAX_STEPS_REACHED
    with pytest.raises(RuntimeError, match="MAX_STEPS_REACHED"):
        phadapt.simulate(system, controller, options=options)


@pytest.mark.parametrize("count", [2, 31, 32, 401])
def test_observe_saved_traces_the_observation_once(count):
    """The saved times are observed in whole groups (one traced, hence one compiled, copy
    of the observation), every time exactly as alone, and `extra` in the padding."""
    import jax
    import jax.numpy as jnp

    from phadapt._sim._closed_loop import observe_saved

    traces = []

    def observation(t, y):
        traces.append(None)
        return {"sum": t + jnp.sum(jnp.sin(y)), "y": 2.0 * y}

    ts = jnp.linspace(0.0, 1.0, count)
    ys = jnp.cos(jnp.arange(3.0 * count)).reshape(count, 3)
    extra = (jnp.asarray(5.0), jnp.array([1.0, 2.0, 3.0]))
    saved, at_extra = jax.jit(lambda a, b: observe_saved(observation, a, b, extra))(ts, ys)
    assert len(traces) == 1
    np.testing.assert_allclose(saved["sum"], ts + np.sum(np.sin(ys), axis=1), rtol=1e-15)
    np.testing.assert_array_equal(saved["y"], 2.0 * ys)
    np.testing.assert_allclose(at_extra["sum"], 5.0 + np.sum(np.sin([1.0, 2.0, 3.0])))
    traces.clear()
    alone = jax.jit(lambda a, b: observe_saved(observation, a, b))(ts, ys)
    assert len(traces) == 1 and alone["y"].shape == (count, 3)


@pytest.mark.parametrize(
    ("members", "group"), [(None, 32), (1, 32), (16, 8), (100, 1), (4096, 1)]
)
def test_observed_members_sets_the_times_per_group(members, group):
    """With ``observed_members=N`` the saved times are observed about OBSERVED_PAIRS / N
    at a time (the scan over groups has that many fewer steps), with the same values."""
    import jax
    import jax.numpy as jnp

    from phadapt._sim._closed_loop import observe_saved

    ts = jnp.linspace(0.0, 1.0, 41)
    ys = jnp.cos(jnp.arange(3.0 * 41)).reshape(41, 3)

    def observation(t, y):
        return {"sum": t + jnp.sum(jnp.sin(y)), "y": 2.0 * y}

    kwargs = {} if members is None else dict(observed_members=members)

    def observed(a, b):
        return observe_saved(observation, a, b, **kwargs)

    jaxpr = jax.make_jaxpr(observed)(ts, ys)
    saved = jax.jit(observed)(ts, ys)
    (scan,) = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert scan.params["length"] == -(-41 // group)
    np.testing.assert_allclose(saved["sum"], ts + np.sum(np.sin(ys), axis=1), rtol=1e-15)
    np.testing.assert_array_equal(saved["y"], 2.0 * ys)


class _ThreeTimesTheEnergy(phadapt.AbstractNominalLaw):
    """A user's nominal law with its own H (three times (36)) and no written-out rate."""

    trajectory: phadapt.AbstractTrajectory
    gains: phadapt.Gains
    dof: int = eqx.field(static=True)
    num_parameters: int = eqx.field(static=True)

    def __init__(self, system, trajectory, gains):
        from phadapt._controllers._base import controller_fields

        fields = controller_fields(system, trajectory, gains)
        self.trajectory, self.gains, self.dof, self.num_parameters = fields

    def control(self, system, t, q, y, zhat):
        u = phadapt.tracking_input(system, system.nominal, self.trajectory, self.gains, t, q, y)
        return u, zhat

    def lyapunov(self, system, t, q, p, zhat):
        return 3.0 * super().lyapunov(system, t, q, p, zhat)


def test_written_out_lyapunov_rate_equals_its_jvp():
    """The PH laws' H (36) and its rate along the field, written out
    (`ph_lyapunov_and_rate`: ``1/2 ybar^T M ybar``, no ``M^{-1}``), equal a JVP of
    `lyapunov` in the direction ``(1, f(t, x))``, for the adaptive law, the nominal
    law (30) and computed torque (through the mass action on a robot chain, through
    ``M(q)`` here), and a law's own H (a user's law here) keeps the JVP."""
    from phadapt._sim import initial_state
    from phadapt._sim._closed_loop import lyapunov, observe, vector_field

    case = phadapt.case("planar_2r")
    system = case.system
    rng = np.random.default_rng(4)
    laws = (
        phadapt.AdaptivePH,
        phadapt.NominalTracking,
        phadapt.ComputedTorque,
        _ThreeTimesTheEnergy,
    )
    for law in laws:
        controller = law(system, case.trajectory, case.gains)
        x0 = initial_state(system, controller, case.trajectory(0.0) + 0.05, None, None)

        def reference(t, x, controller=controller):
            xdot = vector_field(t, x, (system, controller))
            return jax.jvp(
                lambda t_, x_: lyapunov(t_, x_, system, controller),
                (t, x),
                (jnp.ones(()), xdot),
            )

        for _ in range(3):
            x = x0 + 0.2 * jnp.asarray(rng.normal(size=x0.shape))
            t = jnp.asarray(rng.uniform(0.0, 3.0))
            obs = observe(t, x, system, controller)
            value, rate = reference(t, x)
            assert abs(float(obs.lyapunov - value)) <= 1e-13 * abs(float(value))
            assert abs(float(obs.lyapunov_rate - rate)) <= 1e-12 * abs(float(rate))


@pytest.mark.slow
def test_simulate_each_solves_the_laws_in_one_compiled_program(paper):
    """`simulate_each` (what `phadapt reproduce` runs) gives each law's `simulate` to
    rounding, from one XLA compile holding both solves."""
    from phadapt._sim import simulate_each

    system, gains, trajectory = paper
    laws = (
        phadapt.NominalTracking(system, trajectory, gains),
        phadapt.AdaptivePH(system, trajectory, gains),
    )
    kwargs = dict(q0=[0.1, -0.2], t1=3.0, num_save=37)  # a save count no other test uses
    compiled = []

    def listen(event, duration, fun_name=None, **_):
        if event.endswith("backend_compile_duration") and fun_name and "solve" in fun_name:
            compiled.append(fun_name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        together = simulate_each(system, laws, **kwargs)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled == ["jit(_solve_each)"]
    for law, sol in zip(laws, together, strict=True):
        ref = phadapt.simulate(system, law, **kwargs)
        np.testing.assert_array_equal(sol.num_steps, ref.num_steps)
        for name in ("q", "p", "zhat", "u", "lyapunov", "ise"):
            np.testing.assert_allclose(
                getattr(sol, name), getattr(ref, name), rtol=1e-12, atol=1e-14, err_msg=name
            )
    with pytest.raises(ValueError, match="at least one controller"):
        simulate_each(system, (), **kwargs)


def test_overflow_is_non_finite_not_max_steps(paper_loop):
    system, controller = paper_loop
    with pytest.raises(RuntimeError, match="NON_FINITE after 0 steps.*will not help"):
        phadapt.simulate(system, controller, q0=[1e300, 0.0], t1=1.0, num_save=5)
    sol = phadapt.simulate(system, controller, q0=[1e300, 0.0], t1=1.0, num_save=5, throw=False)
    assert sol.status == phadapt.Status.NON_FINITE
