"""The 2R model's autodiff terms against the hand-derived formulas of METHOD.md."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dmass_dq2_2r, input_2r, mass_2r, regressor_2r

import phadapt

rng = np.random.default_rng(42)
POINTS = [
    (rng.uniform(-np.pi, np.pi, 2), rng.normal(size=2), rng.uniform(0, 40)) for _ in range(10)
]


@pytest.mark.parametrize("q, y, t", POINTS)
def test_mass_matrix_matches_eq41(paper, q, y, t):
    system, _, _ = paper
    for theta in (system.nominal, system.real):
        m = system.mass(jnp.asarray(q), theta)
        np.testing.assert_allclose(m, mass_2r(q, theta[0], theta[1]), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("q, y, t", POINTS)
def test_regressor_matches_eq31(paper, q, y, t):
    system, gains, trajectory = paper
    delta = phadapt.regressor(system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y))
    w, a = np.cos([t, t]), -np.sin([t, t])
    np.testing.assert_allclose(delta, regressor_2r(q, y, w, a), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("q, y, t", POINTS[:4])
def test_tracking_input_matches_eq30(paper, q, y, t):
    system, gains, trajectory = paper
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    for theta in (system.nominal, system.real):
        u = phadapt.tracking_input(
            system, theta, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y)
        )
        np.testing.assert_allclose(
            u, input_2r(np.asarray(theta), q, y, t, kp, kd), rtol=1e-12, atol=1e-12
        )


def test_hamiltonian_gradient_matches_autodiff_of_h(paper):
    """The fixed-velocity identity for dH/dq equals jax.grad of H through the solve."""
    system, _, _ = paper
    q, p = jnp.array([0.3, -1.1]), jnp.array([0.7, 0.2])
    theta = system.real
    qdot = system.velocity(q, p, theta)
    direct = jax.grad(system.hamiltonian, argnums=0)(q, p, theta)
    np.testing.assert_allclose(
        system.hamiltonian_gradient_q(q, qdot, theta), direct, rtol=1e-13
    )
    hand = np.array([0.0, -0.5 * qdot @ dmass_dq2_2r(np.asarray(q), 1.0) @ qdot])
    np.testing.assert_allclose(direct, hand, rtol=1e-13, atol=1e-15)


def test_trajectory_derivatives_of_sinusoid():
    trajectory = phadapt.Sinusoid(amplitude=(1.0, 0.5), frequency=(1.0, 2.0))
    qd, qd1, qd2 = trajectory.derivatives(0.7)
    np.testing.assert_allclose(qd, [np.sin(0.7), 0.5 * np.sin(1.4)], rtol=1e-15)
    np.testing.assert_allclose(qd1, [np.cos(0.7), np.cos(1.4)], rtol=1e-15)
    np.testing.assert_allclose(qd2, [-np.sin(0.7), -2 * np.sin(1.4)], rtol=1e-15)


def test_function_trajectory_is_differentiated():
    trajectory = phadapt.FunctionTrajectory(lambda t: jnp.stack([t**3, jnp.exp(t)]))
    _, qd1, qd2 = trajectory.derivatives(2.0)
    np.testing.assert_allclose(qd1, [12.0, np.exp(2.0)], rtol=1e-14)
    np.testing.assert_allclose(qd2, [12.0, np.exp(2.0)], rtol=1e-14)
