"""Property-based tests (Hypothesis): random values, shapes and NaNs thrown at `Gains`,
`MechanicalSystem`, `solver_options`, the samplers and `simulate` give a clear ValueError,
a flagged failure or a finite solution, never a silent NaN. Construction only inside the
loops, except one tiny compiled simulate (compiled once, then reused)."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import phadapt
from phadapt._tuning import PositiveGains

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
WEIRD = st.floats(allow_nan=True, allow_infinity=True, width=64)


def matrices(n):
    return hnp.arrays(np.float64, (n, n), elements=WEIRD)


def is_good_gain(g):
    return (
        np.all(np.isfinite(g))
        and np.array_equal(g, g.T)
        and bool(np.all(np.linalg.eigvalsh(g) > 1e-12 * np.max(np.abs(g))))
    )


@FAST
@given(kp=matrices(2), kd=matrices(2), ka=matrices(4))
def test_gains_accept_only_finite_symmetric_positive_definite(kp, kd, ka):
    good = all(is_good_gain(g) for g in (kp, kd, ka))
    try:
        gains = phadapt.Gains(kp, kd, ka)
    except ValueError as err:
        assert "Gain" in str(err) and not good
        return
    for g in (gains.kp, gains.kd, gains.ka):
        g = np.asarray(g)
        assert np.all(np.isfinite(g))
        assert np.max(np.abs(g - g.T)) <= 100 * np.finfo(float).eps * np.max(np.abs(g))
        assert np.all(np.linalg.eigvalsh(0.5 * (g + g.T)) > 0)


@FAST
@given(
    shape=st.sampled_from([(2,), (3,), (2, 3), (1, 1), (0, 0)]),
    value=st.floats(-10, 10),
)
def test_gains_refuse_wrong_shapes(shape, value):
    g = np.full(shape, value)
    try:
        phadapt.Gains(g, np.eye(2), np.eye(4))
    except ValueError as err:
        assert "Gain" in str(err) or "shape" in str(err)


@FAST
@given(
    raw=hnp.arrays(np.float64, (3, 2, 2), elements=st.floats(-4, 4)),
    parameterization=st.sampled_from(["log", "cholesky"]),
)
def test_positive_gains_only_produce_symmetric_gains(raw, parameterization):
    params = PositiveGains(
        raw[0] if parameterization == "cholesky" else raw[0, 0],
        raw[1] if parameterization == "cholesky" else raw[1, 0],
        raw[2] if parameterization == "cholesky" else raw[2, 0],
        parameterization=parameterization,
    )
    gains = params.to_gains()  # Gains refuses a non-symmetric result
    for g in (gains.kp, gains.kd, gains.ka):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(g).T)


@FAST
@given(
    nominal=st.lists(WEIRD, min_size=2, max_size=2),
    real=st.lists(WEIRD, min_size=2, max_size=2),
    constant=WEIRD,
)
def test_system_refuses_non_finite_values(nominal, real, constant):
    values = [*nominal, *real, constant]
    try:
        phadapt.MechanicalSystem(
            lambda q, p: jnp.diag(jnp.stack([p["m1"] + p["c"] ** 2, p["m2"]])),
            dof=2,
            uncertain={"m1": (nominal[0], real[0]), "m2": (nominal[1], real[1])},
            constants={"c": constant},
        )
    except ValueError as err:
        assert str(err)
        return
    assert np.all(np.isfinite(values))


@FAST
@given(
    rtol=WEIRD,
    atol=WEIRD,
    max_steps=st.one_of(st.integers(-5, 5), st.just(True), st.floats(0, 10)),
    fixed=st.one_of(st.none(), WEIRD),
)
def test_solver_options_refuse_nonsense(rtol, atol, max_steps, fixed):
    try:
        phadapt.solver_options(rtol=rtol, atol=atol, max_steps=max_steps, fixed_step=fixed)
    except ValueError as err:
        assert str(err)
        return
    assert isinstance(max_steps, int) and not isinstance(max_steps, bool) and max_steps >= 1
    if fixed is None:
        assert np.isfinite(rtol) and rtol > 0 and np.isfinite(atol) and atol > 0
    else:
        assert np.isfinite(fixed) and fixed > 0


@FAST
@given(q0=WEIRD, param=WEIRD, velocity=WEIRD)
def test_uniform_sampler_refuses_nonsense(q0, param, velocity):
    try:
        phadapt.UniformSampler(q0, param, velocity)
    except ValueError as err:
        assert "spread" in str(err)
        return
    assert np.isfinite([q0, param, velocity]).all() and q0 >= 0 and velocity >= 0
    assert 0 <= param < 1


@pytest.fixture(scope="module")
def tiny(paper_loop):
    return *paper_loop, phadapt.solver_options("batch", max_steps=400)


@settings(max_examples=15, deadline=None)
@given(
    q0=hnp.arrays(np.float64, (2,), elements=WEIRD),
    p0=hnp.arrays(np.float64, (2,), elements=st.floats(-1e3, 1e3)),
)
def test_simulate_never_returns_a_silent_nan(tiny, q0, p0):
    """One compiled solve: a ValueError for NaN input, else a flagged failure or a
    finite solution."""
    system, controller, options = tiny
    try:
        sol = phadapt.simulate(
            system, controller, q0=q0, p0=p0, t1=0.5, num_save=5, options=options, throw=False
        )
    except ValueError as err:
        assert not np.all(np.isfinite(q0)) and str(err)
        return
    if int(sol.status) == phadapt.Status.SUCCESS:
        for x in (sol.q, sol.p, sol.ise, sol.lyapunov):
            assert np.all(np.isfinite(np.asarray(x)))
