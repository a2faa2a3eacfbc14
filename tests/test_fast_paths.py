"""The speed paths of the closed loop equal what they replace (benchmarks/README.md)."""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

from phadapt._sim import fast_solver
from phadapt._systems import matvec, quadratic, smallest_eigenvalue, solve_spd


def _pendulum(t, y, args):
    return jnp.stack([y[1], -jnp.sin(y[0]) * (1.0 + t) - 0.1 * y[1]])


@pytest.mark.parametrize("solver", [diffrax.Tsit5(), diffrax.Dopri5()])
@pytest.mark.parametrize("adaptive", [True, False])
def test_unrolled_step_equals_diffrax(solver, adaptive):
    controller = (
        diffrax.PIDController(rtol=1e-8, atol=1e-10) if adaptive else diffrax.ConstantStepSize()
    )
    ts = jnp.linspace(0.0, 5.0, 9)
    sols = [
        diffrax.diffeqsolve(
            diffrax.ODETerm(_pendulum),
            s,
            0.0,
            5.0,
            0.05,
            jnp.array([1.0, 0.0]),
            saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=controller,
        )
        for s in (solver, fast_solver(solver))
    ]
    assert type(fast_solver(solver)) is not type(solver)
    np.testing.assert_allclose(sols[1].ys, sols[0].ys, rtol=0, atol=1e-12)
    assert int(sols[1].stats["num_steps"]) == int(sols[0].stats["num_steps"])


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_small_solves_and_products(k):
    rng = np.random.default_rng(k)
    root = rng.normal(size=(k, k))
    a = jnp.asarray(root @ root.T + k * np.eye(k))
    b, c = jnp.asarray(rng.normal(size=k)), jnp.asarray(rng.normal(size=k))
    np.testing.assert_allclose(solve_spd(a, b), np.linalg.solve(a, b), rtol=1e-12)
    np.testing.assert_allclose(matvec(a, b), np.asarray(a) @ np.asarray(b), rtol=1e-13)
    np.testing.assert_allclose(quadratic(b, a, c), b @ a @ c, rtol=1e-12)
    sym = 0.5 * (a + a.T) - 2.0 * jnp.eye(k)
    np.testing.assert_allclose(smallest_eigenvalue(sym), np.linalg.eigvalsh(sym)[0], rtol=1e-12)


@pytest.fixture
def solvers_seen(monkeypatch):
    """The solver types that reach ``diffrax.diffeqsolve`` while the test traces."""
    original, seen = diffrax.diffeqsolve, []

    def spy(terms, solver, *args, **kwargs):
        seen.append(type(solver))
        return original(terms, solver, *args, **kwargs)

    monkeypatch.setattr(diffrax, "diffeqsolve", spy)
    return seen


def test_stages_are_unrolled_only_in_a_vmapped_solve_compiled_to_run_long(paper, solvers_seen):
    """`UnrolledERK` reaches diffrax in `solve_on_lanes` under vmap (a Monte Carlo chunk,
    the tuning cost), and diffrax's own Tsit5 in a single `solve`, in the shared-step
    solve and where asked not to (``unroll_stages=False``: programs compiled to run
    once)."""
    import jax

    import phadapt
    from phadapt._sim import UnrolledERK, solve_batch, solve_on_lanes

    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    x0 = phadapt.initial_state(system, controller, jnp.array([0.1, -0.2]), jnp.zeros(2))
    x0s, ts = jnp.stack([x0, x0]), jnp.linspace(0.0, 1.0, 3)
    thetas = jnp.stack([jnp.asarray(system.real)] * 2)
    options = phadapt.solver_options("batch")
    seen = solvers_seen

    def solver_of(fn, *args):
        seen.clear()
        jax.make_jaxpr(lambda *a: fn(*a))(*args)  # a new function: traced anew
        assert len(seen) == 1
        return seen[0]

    def one(x):
        return phadapt.solve(system, controller, x, ts, options=options).q

    def lanes(xs):
        return jax.vmap(lambda x: solve_on_lanes(system, controller, x, ts, options=options).q)(
            xs
        )

    def shared(xs):
        return solve_batch(system, controller, xs, ts, thetas, options=options).q

    assert solver_of(one, x0) is diffrax.Tsit5
    assert solver_of(lanes, x0s) is UnrolledERK
    assert solver_of(shared, x0s) is diffrax.Tsit5

    def rolled(xs):
        def one(x):
            return solve_on_lanes(
                system, controller, x, ts, options=options, unroll_stages=False
            ).q

        return jax.vmap(one)(xs)

    assert solver_of(rolled, x0s) is diffrax.Tsit5


@pytest.mark.slow
def test_a_monte_carlo_unrolls_the_stages_only_when_it_runs_long(
    paper, solvers_seen, monkeypatch
):
    """Where members are solved by the vmapped solve (here: diffrax picks the first step,
    which `solve_own_steps` does not), a run of at least `UNROLL_MIN_MEMBER_SECONDS`
    solves with `UnrolledERK`, a smaller one with diffrax's Tsit5; both give the same
    numbers to rounding."""
    import phadapt
    from phadapt._sim import UnrolledERK, _batching

    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    seen = solvers_seen
    runs = {}
    probed = phadapt.solver_options("batch", dt0=None)
    # 4 members over 2 s are 8 member-seconds: below the threshold, then at it.
    for threshold, expected in ((9.0, diffrax.Tsit5), (8.0, UnrolledERK)):
        monkeypatch.setattr(_batching, "UNROLL_MIN_MEMBER_SECONDS", threshold)
        seen.clear()
        runs[expected] = phadapt.monte_carlo(
            system, controller, 4, t1=2.0, num_save=5, progress=False, options=probed
        )
        assert set(seen) == {expected}
    rolled, unrolled = runs[diffrax.Tsit5], runs[UnrolledERK]
    np.testing.assert_allclose(unrolled.ise, rolled.ise, rtol=1e-10)
    np.testing.assert_array_equal(unrolled.num_steps, rolled.num_steps)
