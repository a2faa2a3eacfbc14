"""Before the robot: sampled-data control (ZOH), sensors, actuators, robust adaptation
and trajectory initialization, against independent checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit
from scipy.linalg import expm

import phadapt
from phadapt._controllers import (
    BlendedTrajectory,
    DeadZone,
    Projection,
    SigmaModification,
)
from phadapt._sim import Actuator, Deployment, Disturbance, Sensor

T1, NUM_SAVE = 2.0, 11


def _mass_1dof(m=1.0):
    return phadapt.MechanicalSystem(
        mass_matrix=lambda q, th: jnp.reshape(th["m"], (1, 1)) + 0 * q[0],
        dof=1,
        uncertain={"m": (m, m)},
    )


def test_zoh_step_of_a_linear_system_matches_the_matrix_exponential():
    """1-DoF mass, no damping, PD law to q_d = 0: x_{k+1} = Ad x_k + Bd u_k, u_k = -K x_k."""
    m, kp, kd, fs = 2.0, 20.0, 6.0, 50.0
    system = _mass_1dof(m)
    gains = phadapt.Gains(kp=[kp], kd=[kd], ka=[1.0])
    law = phadapt.PDPlusFeedforward(system, lambda t: jnp.zeros(1) * t, gains)
    deployment = Deployment(sample_rate=fs, substeps=8)
    sol = phadapt.simulate(
        system, law, q0=[0.3], p0=[0.5], t1=1.0, num_save=11, deployment=deployment
    )
    h = 1 / fs
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    big = expm(np.block([[a, np.array([[0.0], [1 / m]])], [np.zeros((1, 3))]]) * h)
    ad, bd = big[:2, :2], big[:2, 2:]
    x = np.array([0.3, 0.5 / m])
    qs = [x[0]]
    for k in range(50):
        x = ad @ x + bd @ (-np.array([[kp, kd]]) @ x)
        if (k + 1) % 5 == 0:
            qs.append(x[0])
    np.testing.assert_allclose(sol.q[:, 0], qs, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("law", [phadapt.AdaptivePH])
def test_converges_to_the_continuous_loop_at_first_order(paper, law):
    system, gains, trajectory = paper
    controller = law(system, trajectory, gains)
    kwargs = dict(q0=[0.2, -0.1], t1=T1, num_save=NUM_SAVE)
    ref = phadapt.simulate(system, controller, **kwargs)
    errors = []
    for fs in (100.0, 200.0, 400.0):
        sol = phadapt.simulate(system, controller, deployment=Deployment(fs), **kwargs)
        errors.append(float(jnp.max(jnp.abs(sol.q - ref.q))))
    orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    assert errors[-1] < 4e-3
    np.testing.assert_allclose(orders, 1.0, atol=0.15)


def test_projection_estimates_never_leave_the_box(paper):
    """Sampled law with noise and a disturbance: every saved estimate inside the box."""
    system, gains, trajectory = paper
    box = Projection([0.9, 0.9, 0.0, 0.0], [1.3, 1.3, 1.2, 1.2])
    controller = phadapt.AdaptivePH(system, trajectory, gains, adaptation=box)
    deployment = Deployment(
        500.0,
        sensor=Sensor(q_noise=1e-3, velocity="filtered", tau=0.01),
        actuator=Actuator(disturbance=Disturbance("constant", 0.5)),
    )
    sol = phadapt.simulate(system, controller, t1=T1, num_save=51, deployment=deployment)
    est = np.asarray(sol.estimates)
    assert np.all(est >= np.asarray(box.lower)) and np.all(est <= np.asarray(box.upper))
    assert np.any(np.isclose(est, np.asarray(box.upper))), "the box was never reached"
    assert sol.balance == "none" and not sol.certificate_holds


def test_continuous_projection_keeps_the_lyapunov_inequality(paper):
    system, gains, trajectory = paper
    box = Projection.relative(system.nominal)
    controller = phadapt.AdaptivePH(system, trajectory, gains, adaptation=box)
    sol = phadapt.simulate(system, controller, t1=T1, num_save=201)
    assert sol.balance == "inequality" and sol.certificate_holds
    assert float(jnp.max(sol.energy_residual)) < 1e-8  # dH/dt <= -ybar^T (D + Kd) ybar
    assert float(jnp.min(sol.energy_residual)) < -1e-3  # and the projection acted
    assert float(jnp.min(sol.estimates[:, 2:])) > -1e-6  # friction >= 0 up to solver error


def test_sigma_and_dead_zone_rates(paper):
    system, gains, _ = paper
    tau, zhat = jnp.array([1.0, -2.0, 0.5, 0.0]), jnp.array([0.1, 0.2, -0.3, 0.4])
    sigma = SigmaModification(0.5).rate(tau, zhat, system.nominal, gains.ka, jnp.ones(2))
    np.testing.assert_allclose(sigma, tau - 0.5 * np.diag(gains.ka) * zhat)
    dz = DeadZone(0.1)
    assert np.all(dz.rate(tau, zhat, system.nominal, gains.ka, jnp.array([0.05, 0.0])) == 0)
    np.testing.assert_array_equal(
        dz.rate(tau, zhat, system.nominal, gains.ka, jnp.ones(2)), tau
    )


def test_noise_is_reproducible_at_any_chunk_size(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    deployment = Deployment(
        200.0,
        delay_samples=1,
        sensor=Sensor(q_noise=2e-3, encoder_counts=2048, velocity="difference"),
        actuator=Actuator(jnp.array([8.0, 4.0]), Disturbance("noise", 0.3, 5.0)),
    )
    kwargs = dict(t1=1.0, num_save=11, deployment=deployment, progress=False)
    a = phadapt.monte_carlo(system, controller, 4, chunk=4, **kwargs)
    b = phadapt.monte_carlo(system, controller, 4, chunk=3, **kwargs)
    np.testing.assert_array_equal(a.qbar_final, b.qbar_final)
    np.testing.assert_array_equal(a.saturation_fraction, b.saturation_fraction)
    assert np.all(a.saturation_fraction > 0) and np.all(a.saturation_fraction <= 1)
    assert len(set(np.round(a.qbar_final_norm, 12))) == 4
    summary = a.summary()
    assert summary["certificate_holds"] is False and summary["l2_bound_violations"] is None


def test_blended_trajectory_starts_at_the_measured_state(paper):
    _, _, trajectory = paper
    q0, qdot0 = jnp.array([0.3, -0.2]), jnp.array([0.5, 0.0])
    blended = BlendedTrajectory(trajectory, q0, qdot0, 1.5)
    qr, qr1, _ = blended.derivatives(0.0)
    np.testing.assert_allclose(qr, q0)
    np.testing.assert_allclose(qr1, qdot0)
    for t in (1.5, 2.3):  # q_r = q_d (with two derivatives) from the blend time on
        for x, y in zip(blended.derivatives(t), trajectory.derivatives(t), strict=True):
            np.testing.assert_allclose(x, y, atol=1e-12)
    # C^2 at the blend time: q_r'' continuous from the left.
    np.testing.assert_allclose(
        blended.derivatives(1.5 - 1e-7)[2], trajectory.derivatives(1.5)[2], atol=1e-5
    )


def test_trajectory_initialization_zeroes_the_initial_errors(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    sol = phadapt.simulate(
        system,
        controller,
        q0=[0.4, -0.3],
        t1=1.0,
        num_save=11,
        deployment=Deployment(blend_time=0.5),
    )
    np.testing.assert_allclose(sol.qbar[0], 0.0, atol=1e-14)
    np.testing.assert_allclose(sol.ybar[0], 0.0, atol=1e-14)


def test_bad_deployments_are_refused(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    with pytest.raises(ValueError, match="whole number of samples"):
        phadapt.simulate(system, controller, t1=1.0, num_save=7, deployment=Deployment(100.0))
    with pytest.raises(ValueError, match="give `sample_rate`"):
        Deployment(sensor=Sensor(q_noise=1e-3))
    with pytest.raises(ValueError, match="velocity"):
        Sensor(velocity="magic")
    with pytest.raises(ValueError, match="time constant"):
        Sensor(velocity="filtered")
    with pytest.raises(ValueError, match="torque_limit"):
        Actuator(jnp.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="4 values"):
        phadapt.AdaptivePH(system, trajectory, gains, adaptation=Projection([0.0], [1.0]))
    with pytest.raises(ValueError, match="sample_rate"):
        Deployment(sample_rate=-5.0)


@pytest.mark.slow
def test_tune_through_the_sampled_loop(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    cost = phadapt.TuningCost(horizon=0.5)
    deployment = Deployment(100.0, sensor=Sensor(q_noise=1e-3, velocity="difference"))
    result = phadapt.tune(
        system,
        controller,
        problem=phadapt.TuningProblem(
            train_batch=2, heldout_batch=2, cost=cost, deployment=deployment
        ),
        steps=1,
        progress=False,
    )
    assert np.all(np.isfinite(result.loss_history))
    x0s = phadapt.sample_initial_states(system, controller, cost, 2, jax.random.key(1))
    params = phadapt.PositiveGains.from_gains(gains)
    on_grid = deployment.on_grid([0.0, 0.5])
    value, _, grads = phadapt.batch_cost_and_grad(
        params, system, controller, x0s, cost, on_grid
    )
    leaves = jax.tree.leaves(grads)
    assert np.isfinite(float(value)) and all(np.all(np.isfinite(g)) for g in leaves)
    assert any(np.any(g != 0) for g in leaves)


@pytest.mark.slow
def test_noise_free_samples_skip_the_draws_without_changing_the_loop(paper):
    """Zero sensor noise skips the draws (statically, or by a branch on a traced
    `q_noise`): the same loop as with the draws read as ``0 * w``; a traced nonzero
    `q_noise` still draws."""
    from phadapt._sim import solve_sampled

    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    ts = jnp.linspace(0.0, 0.2, 5)
    x0 = phadapt.initial_state(system, controller, jnp.array([0.2, -0.1]))
    key = jax.random.key(3)

    def final(q_noise):
        deployment = Deployment(200.0, sensor=Sensor(q_noise)).on_grid(ts)
        sol = solve_sampled(system, controller, x0, ts, deployment=deployment, key=key)
        return sol.q[-1]

    static = final(0.0)
    np.testing.assert_allclose(jax.jit(final)(0.0), static, rtol=1e-13, atol=1e-15)
    noisy = jax.jit(final)(1e-3)
    np.testing.assert_allclose(noisy, final(1e-3), rtol=1e-13, atol=1e-15)
    assert np.max(np.abs(noisy - static)) > 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("sample_rate", [1000.0, 40.0])
def test_the_loop_on_lanes_equals_the_plain_loop_member_by_member(paper, sample_rate):
    """`solve_sampled` on batch-last lanes under vmap (what `monte_carlo` runs: the RK4
    stages' sines turned from the sample's own at 1 kHz; at 40 Hz the last stage's shift
    passes the bound at most samples, so the conditional falls back there) against the
    plain loop of each member."""
    from phadapt._sim import solve_sampled

    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    ts = jnp.linspace(0.0, 1.0, 11)
    deployment = Deployment(sample_rate).on_grid(ts)
    rng = np.random.default_rng(7)
    q0s = jnp.asarray(rng.uniform(-1.5, 1.5, (6, 2)))
    thetas = jnp.asarray(system.real * rng.uniform(0.5, 2.0, (6, system.real.size)))
    key = jax.random.key(0)

    def member(q0, theta, lanes):
        plant = system.with_real(theta)
        x0 = phadapt.initial_state(plant, controller, q0)
        sol = solve_sampled(
            plant, controller, x0, ts, deployment=deployment, key=key, lanes=lanes
        )
        return sol.q, sol.estimates

    on_lanes = check_jit(jax.vmap(lambda q0, th: member(q0, th, True)))(q0s, thetas)
    plain = [member(q0, th, False) for q0, th in zip(q0s, thetas, strict=True)]
    for i, (q, estimates) in enumerate(plain):
        np.testing.assert_allclose(on_lanes[0][i], q, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(on_lanes[1][i], estimates, rtol=1e-11, atol=1e-12)
