"""Slotine-Li, computed torque and PD+ in the closed-loop harness, against hand formulas
(2R arm), a linear error ODE, and their Lyapunov identities."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit, mass_2r
from scipy.linalg import expm

import phadapt


def coriolis_2r(q, qdot, m2):
    """The textbook Christoffel C(q, q') of the 2R arm, h = b sin q2 with b = m2."""
    h = m2 * np.sin(q[1])
    return np.array([[-h * qdot[1], -h * (qdot[0] + qdot[1])], [h * qdot[0], 0.0]])


def slotine_li_2r(theta, q, y, t, kp, kd):
    """u = M q_r'' + C q_r' + D q_r' - K s with K = Kd, Lambda = Kd^{-1} Kp, by hand."""
    qd, w, a = np.sin([t, t]), np.cos([t, t]), -np.sin([t, t])
    lam = np.linalg.solve(kd, kp)
    qbar, ybar = q - qd, y - w
    s, qr1, qr2 = ybar + lam @ qbar, w - lam @ qbar, a - lam @ ybar
    m1, m2, d1, d2 = theta
    return (
        mass_2r(q, m1, m2) @ qr2
        + coriolis_2r(q, y, m2) @ qr1
        + np.diag([d1, d2]) @ qr1
        - kd @ s
    ), s


@pytest.fixture(scope="module")
def exact(paper):
    system, gains, trajectory = paper
    return system.with_nominal(system.real), gains, trajectory


def test_coriolis_is_christoffel_for_2r(paper):
    system, _, _ = paper
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qdot, v = rng.normal(size=(3, 2))
        c = phadapt.coriolis(system, system.real, *(jnp.asarray(x) for x in (q, qdot, v)))
        np.testing.assert_allclose(c, coriolis_2r(q, qdot, 1.0) @ v, rtol=1e-13, atol=1e-13)


def test_slotine_li_control_matches_hand_formula(paper):
    system, gains, trajectory = paper
    controller = phadapt.SlotineLi(system, trajectory, gains)
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    rng = np.random.default_rng(4)
    control = eqx.filter_jit(controller.control)
    for _ in range(4):
        q, y, zhat = rng.normal(size=2), rng.normal(size=2), rng.normal(size=4)
        t = float(rng.uniform(0, 10))
        u, zdot = control(system, t, jnp.asarray(q), jnp.asarray(y), jnp.asarray(zhat))
        theta = np.asarray(system.nominal) + zhat
        u_ref, s = slotine_li_2r(theta, q, y, t, kp, kd)
        np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12)
        big_y = phadapt.slotine_li_regressor(
            system, trajectory, gains, t, jnp.asarray(q), jnp.asarray(y)
        )
        np.testing.assert_allclose(zdot, -np.asarray(gains.ka) @ np.asarray(big_y).T @ s)


def test_slotine_li_converges_with_exact_parameters(exact):
    """Exact model, an initial error: qbar -> 0, V never increases, and dV/dt equals
    -(s^T D s + ybar^T Kd ybar + qbar^T Kp Kd^-1 Kp qbar) at every saved state.

    The transient pushes zhat off its exact start (Y^T s != 0), so the error decays
    only as fast as the estimates return; 20 s brings V down by more than 1000x."""
    system, gains, trajectory = exact
    controller = phadapt.SlotineLi(system, trajectory, gains)
    sol = phadapt.simulate(
        system, controller, q0=[0.5, -0.4], p0=[0.3, 0.2], t1=20.0, num_save=201
    )
    norm = np.linalg.norm(np.asarray(sol.qbar), axis=1)
    assert norm[-1] < 1e-2 * norm[0]
    v = np.asarray(sol.lyapunov)
    assert np.all(np.diff(v) <= 1e-12 * v[0])
    assert v[-1] < 1e-3 * v[0]

    def rate_and_dissipation(t, q, p, zhat, integrals):
        x = jnp.concatenate([q, p, zhat, integrals])
        xdot = phadapt.vector_field(t, x, (system, controller))
        _, rate = jax.jvp(
            lambda t_, x_: phadapt.lyapunov(t_, x_, system, controller),
            (t, x),
            (jnp.ones_like(t), xdot),
        )
        y = system.velocity(q, p, system.real)
        return rate, controller.dissipation(system, t, q, y)

    integrals = jnp.stack([sol.ise, sol.ybar_l2_squared, sol.control_effort], axis=1)
    rate, diss = check_jit(jax.vmap(rate_and_dissipation))(
        sol.ts, sol.q, sol.p, sol.zhat, integrals
    )
    assert float(jnp.max(diss)) > 1.0
    np.testing.assert_allclose(rate, -diss, rtol=0, atol=1e-9 * float(jnp.max(diss)))
    # The solution carries the same certificate through the controller's hooks.
    np.testing.assert_allclose(sol.dissipation, diss, rtol=1e-12, atol=1e-14)
    assert float(jnp.max(jnp.abs(sol.energy_residual))) <= 1e-9 * float(jnp.max(diss))


def test_slotine_li_exact_parameters_on_trajectory_stay_put(exact):
    system, gains, trajectory = exact
    controller = phadapt.SlotineLi(system, trajectory, gains)
    p0 = system.mass(trajectory(0.0), system.real) @ trajectory.derivatives(0.0)[1]
    sol = phadapt.simulate(system, controller, p0=p0, t1=10.0, num_save=51)
    assert np.max(np.abs(sol.qbar)) < 1e-9
    assert np.max(np.abs(sol.zhat)) < 1e-9


@pytest.mark.slow
def test_slotine_li_adapts_on_the_paper_case(paper):
    system, gains, trajectory = paper
    sol = phadapt.simulate(system, phadapt.SlotineLi(system, trajectory, gains), t1=40.0)
    v = np.asarray(sol.lyapunov)
    assert np.all(np.diff(v) <= 1e-12 * v[0])
    assert np.max(np.abs(sol.qbar[-1])) < 5e-3
    start = np.abs(np.asarray(system.nominal - system.real))
    # Slower than the PH law's on this trajectory (see the comparison), but every
    # estimate has moved towards its real value.
    assert np.all(np.abs(np.asarray(sol.estimates[-1] - system.real)) < 0.7 * start)


def test_computed_torque_exact_model_gives_linear_error_dynamics(exact):
    """Acceleration outer loop, exact model: qbar'' + Kd' qbar' + Kp' qbar = 0."""
    system, _, trajectory = exact
    gains = phadapt.Gains.diagonal([4.0, 9.0], [3.0, 2.0], [1.0, 1.0, 1.0, 1.0])
    controller = phadapt.ComputedTorque(system, trajectory, gains, outer_loop="acceleration")
    q0, ydot0 = np.array([0.3, -0.2]), np.array([0.1, 0.4])
    p0 = mass_2r(q0, 1.0, 1.0) @ (np.cos([0.0, 0.0]) + ydot0)
    ts = np.linspace(0.0, 6.0, 31)
    options = phadapt.solver_options("simulate", rtol=1e-11, atol=1e-12)
    sol = phadapt.simulate(system, controller, q0=q0, p0=p0, ts=ts, options=options)
    a = np.block(
        [[np.zeros((2, 2)), np.eye(2)], [-np.asarray(gains.kp), -np.asarray(gains.kd)]]
    )
    ref = np.stack([expm(a * t) @ np.concatenate([q0, ydot0]) for t in ts])
    np.testing.assert_allclose(sol.qbar, ref[:, :2], atol=1e-8)
    np.testing.assert_allclose(sol.ybar, ref[:, 2:], atol=1e-8)


def test_computed_torque_torque_form_by_hand(paper):
    system, gains, trajectory = paper
    controller = phadapt.ComputedTorque(system, trajectory, gains)
    kp, kd = np.asarray(gains.kp), np.asarray(gains.kd)
    rng = np.random.default_rng(5)
    for _ in range(3):
        q, y = rng.normal(size=2), rng.normal(size=2)
        t = float(rng.uniform(0, 10))
        qd, w, a = np.sin([t, t]), np.cos([t, t]), -np.sin([t, t])
        m1, m2, d1, d2 = np.asarray(system.nominal)
        ref = (
            mass_2r(q, m1, m2) @ a
            + coriolis_2r(q, y, m2) @ y
            + np.diag([d1, d2]) @ y
            - kp @ (q - qd)
            - kd @ (y - w)
        )
        u, _ = controller.control(system, t, jnp.asarray(q), jnp.asarray(y), jnp.zeros(4))
        np.testing.assert_allclose(u, ref, rtol=1e-12, atol=1e-12)


def test_pd_plus_exact_model_satisfies_energy_balance(exact):
    system, gains, trajectory = exact
    controller = phadapt.PDPlusFeedforward(system, trajectory, gains)
    sol = phadapt.simulate(system, controller, q0=[0.5, -0.5], p0=[0.2, 0.0], t1=15.0)
    scale = float(np.max(sol.dissipation))
    assert np.max(np.abs(sol.energy_residual)) <= 1e-8 * scale
    assert np.max(np.abs(sol.qbar[-1])) < 1e-4


@pytest.mark.slow
def test_new_controllers_vmap_like_a_loop(paper):
    """phadapt.solve under jax.vmap over initial states equals single solves (computed
    torque goes through vmap in tests/test_compare.py)."""
    system, gains, trajectory = paper
    ts = jnp.linspace(0.0, 3.0, 7)
    q0s = jnp.array([[0.1, -0.2], [0.4, 0.3], [-0.3, 0.0]])
    options = phadapt.solver_options("simulate", max_steps=4096, dt0=0.01)
    for controller in (phadapt.SlotineLi(system, trajectory, gains),):

        def one(q0, controller=controller):
            x0 = phadapt.initial_state(system, controller, q0=q0)
            return phadapt.solve(system, controller, x0, ts, options=options).q

        batched = eqx.filter_jit(jax.vmap(one))(q0s)
        for i in range(q0s.shape[0]):
            single = phadapt.simulate(
                system, controller, q0=q0s[i], ts=ts,
                options=phadapt.solver_options("simulate", dt0=0.01),
            )  # fmt: skip
            np.testing.assert_allclose(batched[i], single.q, rtol=0, atol=1e-7)


def test_bad_controller_arguments(paper):
    system, gains, trajectory = paper
    with pytest.raises(ValueError, match="outer_loop"):
        phadapt.ComputedTorque(system, trajectory, gains, outer_loop="joint")
    small = phadapt.Gains.diagonal([1.0, 1.0], [1.0, 1.0], [1.0])
    with pytest.raises(ValueError, match="`ka` must be"):
        phadapt.SlotineLi(system, trajectory, small)


def _phadapt_classes(base):
    """``base`` and every subclass of it defined in phadapt."""
    found, todo = [], [base]
    while todo:
        cls = todo.pop()
        if cls.__module__.startswith("phadapt"):
            found.append(cls)
        todo.extend(cls.__subclasses__())
    return found


def _pattern_violations(classes) -> list:
    """Where `classes` break equinox's abstract/final pattern: a concrete class that is
    subclassed, or whose fields or ``__init__`` are not all defined in one class of its
    hierarchy (the class itself, or one abstract base holding them for several laws)."""
    import dataclasses

    def declares_fields(cls):
        if not dataclasses.is_dataclass(cls):
            return False
        names = {f.name for f in dataclasses.fields(cls)}
        return bool(names & set(vars(cls).get("__annotations__", {})))

    def writes_init(cls):  # a hand-written __init__, not the dataclass-made one
        code = getattr(vars(cls).get("__init__"), "__code__", None)
        return code is not None and code.co_filename != "<string>"

    found = []
    for cls in classes:
        if cls.__name__.startswith("Abstract"):
            continue
        if any(c in classes for c in cls.__subclasses__()):
            found.append((cls, "subclassed"))
        homes = {c for c in cls.__mro__ if declares_fields(c)}
        inits = {c for c in cls.__mro__ if writes_init(c)}
        if len(homes) > 1 or not inits <= homes:
            found.append((cls, "fields or __init__ in several classes"))
    return found


@pytest.mark.parametrize(
    "base",
    [
        phadapt.AbstractController,
        phadapt.AbstractTrajectory,
        phadapt.AbstractAdaptation,
    ],
)
def test_abstract_final_pattern(base):
    """Every phadapt class below `base` is abstract or final, with its fields and
    ``__init__`` in one class (equinox's abstract/final pattern)."""
    classes = _phadapt_classes(base)
    assert len(classes) >= 4
    assert _pattern_violations(classes) == []


def test_the_pattern_check_can_fail():
    """A law adding a field to a base that holds the fields, and a subclassed law, are
    caught."""
    from phadapt._controllers._base import AbstractStandardNominalLaw

    class Extra(AbstractStandardNominalLaw):
        extra: float = 1.0

        def control(self, system, t, q, y, zhat):
            return y, zhat

    class Tweaked(phadapt.NominalTracking):
        pass

    found = _pattern_violations([Extra, phadapt.NominalTracking, Tweaked])
    assert (Extra, "fields or __init__ in several classes") in found
    assert (phadapt.NominalTracking, "subclassed") in found


def test_adaptations_check_that_they_fit(paper):
    """Each adaptation checks its own per-parameter values and gain when the law is built."""
    system, gains, trajectory = paper
    m = system.num_parameters
    phadapt.AdaptivePH(
        system, trajectory, gains, adaptation=phadapt.Projection(-np.ones(m), np.ones(m))
    )
    with pytest.raises(ValueError, match="projection bounds need 4 values"):
        phadapt.AdaptivePH(
            system, trajectory, gains, adaptation=phadapt.Projection(-np.ones(3), np.ones(3))
        )
    with pytest.raises(ValueError, match="diagonal `ka`"):
        full = phadapt.Gains(gains.kp, gains.kd, gains.ka + 0.1)
        phadapt.SlotineLi(
            system, trajectory, full, adaptation=phadapt.Projection(-np.ones(m), np.ones(m))
        )
    with pytest.raises(ValueError, match="`prior` needs 4 values"):
        phadapt.SlotineLi(
            system, trajectory, gains, adaptation=phadapt.SigmaModification(0.1, np.ones(2))
        )
    assert phadapt.PlainAdaptation().check_fits(m, gains.ka) is None
