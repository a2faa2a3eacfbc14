"""`phadapt._sim._lanes.lane_vmap` (element-by-element batch-last evaluation) against ``jax.vmap``."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit
from jax import lax

import phadapt
from phadapt import SolverOptions, solve
from phadapt._sim import NotLaneable, lane_vmap, lane_vmap_or_vmap, solve_on_lanes
from phadapt._sim._shared_step import _member_vector_field

N = 5
RNG = np.random.default_rng(11)


@pytest.fixture(autouse=True)
def _fresh_rng():
    """Every test draws the same inputs, whichever tests ran before it in its worker."""
    global RNG
    RNG = np.random.default_rng(11)


#: solver, step control, dt0, max_steps, adjoint of the solve comparisons
_SOLVE_OPTIONS = SolverOptions(
    diffrax.Tsit5(),
    diffrax.PIDController(rtol=1e-8, atol=1e-10),
    0.01,
    4096,
    diffrax.RecursiveCheckpointAdjoint(),
)


def _vmapped(fn, in_axes):
    return jax.vmap(fn, in_axes=in_axes, out_axes=-1)


def _closed_loop_cases():
    paper = phadapt.planar_2r()
    gains, trajectory = phadapt.paper_gains(), phadapt.paper_trajectory()
    vertical = phadapt.vertical_2r()
    pendulum = phadapt.pendulum()
    chain = phadapt.planar_chain(3)
    chain_gains = phadapt.Gains.diagonal([20.0] * 3, [10.0] * 3, [3.0] * 3 + [10.0] * 3)
    return {
        "2r-adaptive": (paper, phadapt.AdaptivePH(paper, trajectory, gains)),
        "2r-nominal": (paper, phadapt.NominalTracking(paper, trajectory, gains)),
        "2r-slotine-li": (paper, phadapt.SlotineLi(paper, trajectory, gains)),
        "2r-computed-torque": (paper, phadapt.ComputedTorque(paper, trajectory, gains)),
        "vertical-adaptive": (vertical, phadapt.AdaptivePH(vertical, trajectory, gains)),
        "pendulum-adaptive": (
            pendulum,
            phadapt.AdaptivePH(
                pendulum,
                phadapt.Sinusoid(np.ones(1), np.ones(1)),
                phadapt.Gains.diagonal([10.0], [2.0], [1.0, 1.0]),
            ),
        ),
        "chain3-adaptive": (
            chain,
            phadapt.AdaptivePH(chain, phadapt.Sinusoid(np.ones(3), np.ones(3)), chain_gains),
        ),
    }


@pytest.mark.parametrize("name", list(_closed_loop_cases()))
def test_closed_loop_right_hand_side_equals_vmap(name):
    """Every model and controller goes through the lanes (no fallback) and agrees."""
    system, controller = _closed_loop_cases()[name]
    n = system.dof * 2 + controller.num_adaptive_states(system) + 3
    xs = jnp.asarray(RNG.normal(size=(n, N)) * 0.5)
    thetas = jnp.asarray(
        np.asarray(system.real)[:, None] * (1 + 0.2 * RNG.uniform(-1, 1, (system.real.size, N)))
    )
    in_axes = (None, -1, -1, None, None)
    got = check_jit(lane_vmap(_member_vector_field, in_axes))(
        0.7, xs, thetas, system, controller
    )
    want = check_jit(_vmapped(_member_vector_field, in_axes))(
        0.7, xs, thetas, system, controller
    )
    assert got.shape == want.shape == (n, N)
    np.testing.assert_allclose(
        got, want, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(want)))
    )


def _many_primitives(x, a, s):
    """A function using most structural primitives, a dot with batch dims, and reductions."""
    m = jnp.reshape(x[:4], (2, 2))
    batched = jnp.einsum("bij,bjk->bik", jnp.stack([m, m.T]), jnp.stack([a, a @ m]))
    padded = lax.pad(x, s, [(2, -1, 1)])
    rolled = jnp.concatenate([jnp.flip(x[1:]), x[:1]])
    pieces = jnp.split(x[:6], 3)
    return {
        "batched": batched,
        "padded": padded,
        "cumsum": jnp.cumsum(x[::-1]) + lax.cumsum(x, reverse=True),
        "cumprod": jnp.cumprod(1.0 + 0.1 * x),
        "reductions": jnp.stack([jnp.max(x), jnp.min(rolled), jnp.prod(x[:3]), s * x.sum()]),
        "where": jnp.where(x > 0.1, jnp.sin(x) ** 3, jnp.clip(x, -0.2, 0.3)),
        "iota": jnp.arange(6.0) * pieces[1].sum() + jnp.linalg.norm(pieces[2]),
        "slice": lax.dynamic_slice(x, (2,), (3,)) + x[1:7:2] / (1.0 + x[4:7] ** 2),
        "custom_jvp": jax.nn.relu(x) + jax.nn.softplus(x) + jnp.exp(-(x**2)),
        "transpose": jnp.transpose(jnp.reshape(x, (2, 2, 2)), (2, 0, 1)) * a[0, 1],
    }


def test_structural_primitives_equal_vmap():
    xs = jnp.asarray(RNG.normal(size=(8, N)))
    a = jnp.asarray(RNG.normal(size=(2, 2)))
    in_axes = (-1, None, None)
    got = check_jit(lane_vmap(_many_primitives, in_axes))(xs, a, 0.3)
    want = check_jit(_vmapped(_many_primitives, in_axes))(xs, a, 0.3)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-13, atol=1e-13, err_msg=key)


def test_constants_fold_and_repeated_operations_are_bound_once():
    """``1 * x``, ``0 * x`` and ``x + 0`` vanish; the same ``cos(x)`` is bound once, and
    ``sin(x)`` comes with it (one platform-dependent conditional for the pair)."""

    def fn(x):
        scaled = (x * 1.0 + 0.0) * jnp.array([0.0, 1.0, 2.0])
        return scaled + jnp.cos(x[0]) + jnp.cos(x[0]) + jnp.sin(x[0])

    jaxpr = jax.make_jaxpr(lane_vmap(fn, (-1,)))(jnp.ones((3, N)))
    names = [eqn.primitive.name for eqn in jaxpr.eqns]
    assert names.count("mul") == 1  # only 2 * x[2]
    assert names.count("cond") == 1 and "cos" not in names and "sin" not in names
    xs = jnp.asarray(RNG.normal(size=(3, N)))
    np.testing.assert_allclose(lane_vmap(fn, (-1,))(xs), _vmapped(fn, (-1,))(xs), rtol=1e-15)


def test_sin_and_cos_on_lanes_are_within_an_ulp():
    """The lanes' shared-reduction sin/cos (`_sincos`) against numpy's on wide ranges:
    within 1 ulp of the result (numpy's own are within half an ulp of the true value),
    within 1e-20 absolute next to multiples of pi/2, and XLA's own past the limit, for
    NaN and for infinities."""
    from phadapt._sim._lanes._transcendentals import _SINCOS_LIMIT, _sin_and_cos, _sincos

    rng = np.random.default_rng(3)
    xs = np.concatenate(
        [
            rng.uniform(-1.0, 1.0, 20000),
            rng.uniform(-50.0, 50.0, 20000),
            rng.uniform(-0.99, 0.99, 20000) * _SINCOS_LIMIT,
            np.ldexp(1.0, -np.arange(1, 1020, 7)),
            np.arange(1, 4000) * (np.pi / 2),
        ]
    )
    xs = np.concatenate([xs, -xs, [0.0]])
    sin, cos = map(np.asarray, jax.jit(_sincos)(jnp.asarray(xs)))
    for got, want in ((sin, np.sin(xs)), (cos, np.cos(xs))):
        error = np.abs(got - want)
        tiny = np.abs(want) < 1e-6  # next to a multiple of pi/2: absolute error counts
        assert np.all(error[~tiny] <= np.spacing(np.abs(want[~tiny])))
        assert np.all(error[tiny] <= 1e-20)
    special = jnp.asarray([0.5, np.nan, np.inf, -np.inf, 2.0 * _SINCOS_LIMIT, 1e300])
    sin, cos = jax.jit(_sin_and_cos)(special)
    np.testing.assert_array_equal(sin, jnp.sin(special))
    np.testing.assert_array_equal(cos, jnp.cos(special))


def test_a_known_sine_turned_by_a_small_shift_is_within_two_ulp():
    """`_shifted_sin_and_cos` (``sin(a + d)`` from ``sin a``, ``cos a`` and a small ``d``)
    against the angle-addition formulas in long double: within 2 ulp where the result is
    larger than the shift bound, within 1e-17 absolute elsewhere (the sine of ``a`` carries
    an ulp of its own); a lane past the bound, or NaN, sends every lane to `_sin_and_cos`
    of the sum, bit for bit."""
    from phadapt._sim._lanes._transcendentals import (
        _SMALL_SHIFT,
        _shifted_sin_and_cos,
        _sin_and_cos,
        _sincos,
    )

    if np.finfo(np.longdouble).eps >= np.finfo(np.float64).eps:
        pytest.skip("the reference needs a long double wider than float64")
    rng = np.random.default_rng(5)
    a = np.concatenate(
        [rng.uniform(-1.0, 1.0, 20000), rng.uniform(-50.0, 50.0, 20000)]
        + [np.arange(1, 2000) * (np.pi / 2)]
    )
    d = rng.uniform(-1.0, 1.0, a.size) * _SMALL_SHIFT * rng.choice([1.0, 1e-3, 1e-9], a.size)
    sin_a, cos_a = jax.jit(_sincos)(jnp.asarray(a))
    turn = jax.jit(_shifted_sin_and_cos)
    sin, cos = map(np.asarray, turn(sin_a, cos_a, jnp.asarray(d), jnp.asarray(a + d)))
    wide_a, wide_d = np.longdouble(a), np.longdouble(d)
    want_sin = np.sin(wide_a) * np.cos(wide_d) + np.cos(wide_a) * np.sin(wide_d)
    want_cos = np.cos(wide_a) * np.cos(wide_d) - np.sin(wide_a) * np.sin(wide_d)
    for got, want in ((sin, want_sin), (cos, want_cos)):
        error = np.abs(np.longdouble(got) - want).astype(float)
        size = np.abs(want).astype(float)
        large = size > _SMALL_SHIFT
        assert np.all(error[large] <= 2 * np.spacing(size[large]))
        assert np.all(error[~large] <= 1e-17)
    for bad in (2 * _SMALL_SHIFT, np.nan):
        shifts = jnp.asarray(d[:8]).at[3].set(bad)
        x = jnp.asarray(a[:8]) + shifts
        got = turn(sin_a[:8], cos_a[:8], shifts, x)
        for g, w in zip(got, jax.jit(_sin_and_cos)(x), strict=True):
            np.testing.assert_array_equal(g, w)


def test_lanes_turn_a_known_sine_for_a_shifted_angle(monkeypatch):
    """Where the sine of ``a`` is known, ``sin(a + d)`` and ``cos(a - d)`` come from it
    (`_shifted_sin_and_cos`; an RK4 stage's ``M(q + dt k)`` after ``M(q)``), ``sin(2 a)``
    does not; the values equal ``jax.vmap``'s to rounding."""
    from phadapt._sim._lanes import _interpreter

    calls = []
    original = _interpreter._shifted_sin_and_cos
    monkeypatch.setattr(
        _interpreter, "_shifted_sin_and_cos", lambda *a: calls.append(1) or original(*a)
    )

    def fn(x):
        a, d = x[0], 1e-3 * x[1]
        return jnp.stack(
            [jnp.sin(a), jnp.sin(a + d), jnp.cos(a + d), jnp.cos(d + a), jnp.cos(a - d)]
            + [jnp.sin(2.0 * a), jnp.sin(x[1] + x[0])]
        )

    xs = jnp.asarray(RNG.normal(size=(2, N)))
    np.testing.assert_allclose(
        lane_vmap(fn, (-1,))(xs), _vmapped(fn, (-1,))(xs), rtol=1e-15, atol=1e-16
    )
    # a + d, d + a and a - d; not x1 + x0 (its offset is no lane scaled down by a
    # constant, as an RK4 stage's is) nor 2 a (no sum)
    assert len(calls) == 3


@pytest.mark.parametrize(
    "fn",
    [
        lambda x: jnp.linalg.solve(jnp.eye(5) * 2.0 + jnp.outer(x, x), x),
        lambda x: lax.cond(x[0] > 0, lambda v: v, lambda v: -v, x),
        lambda x: x[jnp.argmax(x)] * x,
    ],
    ids=["lapack", "cond", "gather"],
)
def test_unsupported_functions_raise_and_fall_back_to_vmap(fn):
    xs = jnp.asarray(RNG.normal(size=(5, N)))
    with pytest.raises(NotLaneable):
        lane_vmap(fn, (-1,))(xs)
    np.testing.assert_allclose(
        lane_vmap_or_vmap(fn, (-1,))(xs), _vmapped(fn, (-1,))(xs), rtol=1e-14
    )


def test_a_non_finite_member_stays_in_its_own_lane(paper_loop):
    system, controller = paper_loop
    xs = jnp.asarray(RNG.normal(size=(11, N)) * 0.5)
    bad = xs.at[1, 0].set(jnp.nan)  # member 0's q2: the lane that feeds cos(q2)
    thetas = jnp.tile(system.real[:, None], (1, N))
    fn = check_jit(lane_vmap(_member_vector_field, (None, -1, -1, None, None)))
    clean, dirty = (
        fn(0.2, xs, thetas, system, controller),
        fn(0.2, bad, thetas, system, controller),
    )
    assert not np.all(np.isfinite(dirty[:, 0]))
    # The NaN lane's sine and cosine come from XLA's own functions (`_sin_and_cos` falls
    # back for the whole lane), which agree with the vectorised ones to an ulp, not bit
    # for bit: the other members are the same numbers to rounding, and finite.
    assert np.all(np.isfinite(dirty[:, 1:]))
    np.testing.assert_allclose(dirty[:, 1:], clean[:, 1:], rtol=1e-14, atol=1e-15)


def test_bad_batch_axes_are_refused():
    with pytest.raises(ValueError, match="last-axis size"):
        lane_vmap(lambda x, y: x + y, (-1, -1))(jnp.ones((2, 3)), jnp.ones((2, 4)))
    with pytest.raises(ValueError, match="expected 2 arguments"):
        lane_vmap(lambda x, y: x + y, (-1, -1))(jnp.ones((2, 3)))


def test_observation_on_lanes_equals_vmap():
    """`observe` (input, H (36) and its JVP rate, lambda_min) per (time, member) lane."""
    from phadapt._sim._shared_step import _member_observation

    system, controller = _closed_loop_cases()["2r-adaptive"]
    ts = jnp.asarray(RNG.uniform(0.0, 40.0, N))
    xs = jnp.asarray(RNG.normal(size=(11, N)) * 0.5)
    thetas = jnp.tile(system.real[:, None], (1, N)) * 1.1
    in_axes = (-1, -1, -1, None, None)
    got = check_jit(lane_vmap(_member_observation, in_axes))(ts, xs, thetas, system, controller)
    want = check_jit(_vmapped(_member_observation, in_axes))(ts, xs, thetas, system, controller)
    for name in ("qbar", "ybar", "u", "estimates", "lyapunov", "lyapunov_rate", "lambda_min"):
        np.testing.assert_allclose(
            getattr(got, name), getattr(want, name), rtol=1e-12, atol=1e-12, err_msg=name
        )


@pytest.mark.slow
def test_solve_on_lanes_under_vmap_equals_solve():
    """`solve_on_lanes` (lanes under vmap, via custom_vmap) against the plain `solve`."""
    system, controller = _closed_loop_cases()["2r-adaptive"]
    ts = jnp.linspace(0.0, 2.0, 5)
    q0s = jnp.asarray(RNG.uniform(-0.5, 0.5, (3, 2)))
    thetas = jnp.asarray(np.asarray(system.real) * (1 + RNG.uniform(-0.2, 0.2, (3, 4))))

    def member(fn):
        def run(q0, theta):
            plant = system.with_real(theta)
            x0 = phadapt.initial_state(plant, controller, q0)
            return fn(plant, controller, x0, ts, options=_SOLVE_OPTIONS)

        return check_jit(jax.vmap(run))(q0s, thetas)

    got, want = member(solve_on_lanes), member(solve)
    np.testing.assert_array_equal(got.num_steps, want.num_steps)
    for name in ("q", "p", "zhat", "u", "lyapunov", "energy_residual", "ise"):
        np.testing.assert_allclose(
            getattr(got, name), getattr(want, name), rtol=1e-10, atol=1e-12, err_msg=name
        )


@pytest.mark.slow
def test_reverse_mode_through_lanes_equals_plain_solve():
    """The custom_vjp of `lane_batched`: d(mean ISE)/d(Kp, Ka) under vmap, on lanes."""
    system, controller = _closed_loop_cases()["2r-adaptive"]
    ts = jnp.linspace(0.0, 2.0, 3)
    q0s = jnp.asarray(RNG.uniform(-0.5, 0.5, (3, 2)))

    def cost(fn, kp, ka):
        ctrl = eqx.tree_at(lambda c: (c.gains.kp, c.gains.ka), controller, (kp, ka))

        def one(q0):
            x0 = phadapt.initial_state(system, ctrl, q0)
            sol = fn(system, ctrl, x0, ts, options=_SOLVE_OPTIONS)
            return sol.ise[-1] + 1e-3 * sol.control_effort[-1]

        return jnp.mean(jax.vmap(one)(q0s))

    gains = (controller.gains.kp, controller.gains.ka)
    got = check_jit(jax.grad(lambda *g: cost(solve_on_lanes, *g), argnums=(0, 1)))(*gains)
    want = check_jit(jax.grad(lambda *g: cost(solve, *g), argnums=(0, 1)))(*gains)
    for a, b in zip(got, want, strict=True):
        assert float(jnp.max(jnp.abs(b))) > 1e-8
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_chunk_traces_the_closed_loop_once_per_use(monkeypatch):
    """A Monte Carlo chunk traces the closed loop's Python code once for the right-hand
    side and once for the observation: the lane attempt, the vmap fallback and the
    solver's start (a shared t0) reuse those traces, and a second run reuses the chunk."""
    from phadapt._sim import _closed_loop
    from phadapt._systems._models import PAPER_CONSTANTS, PAPER_PARAMETERS, planar_2r_damping

    traces = []
    rates = _closed_loop._rates
    monkeypatch.setattr(_closed_loop, "_rates", lambda *a: traces.append(1) or rates(*a))
    mass = phadapt.planar_2r().mass_matrix
    system = phadapt.MechanicalSystem(
        mass_matrix=lambda q, params: mass(q, params),  # a new function: nothing cached
        damping=planar_2r_damping,
        dof=2,
        uncertain=PAPER_PARAMETERS,
        constants=PAPER_CONSTANTS,
    )
    law = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    # The users' promotion rules: diffrax evaluates a term's vector field under "standard"
    # promotion, so the suite's "strict" gives the solver's start a trace of its own.
    with jax.numpy_dtype_promotion("standard"):
        for _ in range(2):
            phadapt.monte_carlo(system, law, 4, t1=0.5, num_save=3, progress=False)
            assert len(traces) == 2
