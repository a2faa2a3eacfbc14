"""Each member's own adaptive steps on batch-last lanes (`solve_own_steps`, the default
Monte Carlo path) against the vmapped per-member solve it replaces."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit

import phadapt
from phadapt import SolverOptions
from phadapt._sim import own_steps_apply, solve_own_steps

TS = jnp.linspace(0.0, 4.0, 9)
BATCH = phadapt.solver_options("batch")


@pytest.fixture(scope="module")
def case(paper):
    system, gains, trajectory = paper
    controller = phadapt.AdaptivePH(system, trajectory, gains)
    rng = np.random.default_rng(5)
    q0 = np.asarray(trajectory.derivatives(0.0)[0]) + rng.uniform(-0.5, 0.5, (5, 2))
    p0 = rng.uniform(-0.3, 0.3, (5, 2))
    thetas = jnp.asarray(np.asarray(system.real) * (1 + rng.uniform(-0.3, 0.3, (5, 4))))
    x0s = jnp.stack(
        [phadapt.initial_state(system, controller, q, p) for q, p in zip(q0, p0, strict=True)]
    )
    return system, controller, thetas, x0s


def _vmapped(case, options, x0s=None):
    system, controller, thetas, x0 = case
    x0s = x0 if x0s is None else x0s

    def member(x0_, theta):
        return phadapt.solve(system.with_real(theta), controller, x0_, TS, options=options)

    return check_jit(jax.vmap(member))(x0s, thetas)


def _own(case, options, x0s=None, **kwargs):
    system, controller, thetas, x0 = case
    x0s = x0 if x0s is None else x0s
    run = eqx.filter_jit(
        lambda x, th, opts: solve_own_steps(
            system, controller, x, TS, th, options=opts, **kwargs
        )
    )
    return run(x0s, thetas, options)


@pytest.mark.slow
def test_takes_the_steps_of_the_vmapped_solve(case):
    """The same accepted steps per member (not a shared count) and the same states, to
    rounding, as ``jax.vmap(solve)`` at the Monte Carlo defaults and at a tight tolerance."""
    tight = phadapt.solver_options("batch", rtol=1e-9, atol=1e-11)
    for options in (BATCH, tight):
        ref, sol = _vmapped(case, options), _own(case, options)
        np.testing.assert_array_equal(sol.status, 0)
        np.testing.assert_array_equal(sol.num_steps, ref.num_steps)
        assert len(set(np.asarray(sol.num_steps).tolist())) > 1  # the members' own counts
        for name in ("q", "p", "zhat", "ise", "ybar_l2_squared", "control_effort", "u"):
            np.testing.assert_allclose(
                getattr(sol, name), getattr(ref, name), rtol=1e-11, atol=1e-12, err_msg=name
            )
    assert int(_own(case, tight).num_steps.min()) > int(_own(case, BATCH).num_steps.max())


@pytest.mark.slow
def test_a_member_short_of_max_steps_fails_alone(case):
    """With a step budget (accepted and rejected steps) that some members need more of,
    exactly those fail with MAX_STEPS_REACHED, as in the vmapped solve."""
    counts = np.asarray(_own(case, BATCH).num_steps)  # accepted steps only
    budget = int(counts.max()) + 3
    options = phadapt.solver_options("batch", max_steps=budget)
    ref, sol = _vmapped(case, options), _own(case, options)
    np.testing.assert_array_equal(sol.status, ref.status)
    failed = np.asarray(sol.status) == phadapt.Status.MAX_STEPS_REACHED
    assert 0 < failed.sum() < failed.size
    ok = ~failed
    np.testing.assert_allclose(np.asarray(sol.q)[ok], np.asarray(ref.q)[ok], atol=1e-12)


@pytest.mark.slow
def test_a_member_with_a_non_finite_rate_stops_and_is_flagged_alone(case):
    """Member 1 starts NaN: it is flagged NON_FINITE after no accepted step (it does not
    reject steps up to `max_steps`), and the others are solved as on their own."""
    _, _, _, x0s = case
    bad = x0s.at[1, 0].set(jnp.nan)
    ref, sol = _vmapped(case, BATCH, bad), _own(case, BATCH, bad)
    expected = np.zeros(x0s.shape[0], int)
    expected[1] = phadapt.Status.NON_FINITE
    np.testing.assert_array_equal(sol.status, expected)
    np.testing.assert_array_equal(ref.status, expected)
    assert int(sol.num_steps[1]) == 0
    others = np.array([0, 2, 3, 4])
    np.testing.assert_array_equal(sol.num_steps[others], ref.num_steps[others])
    np.testing.assert_allclose(sol.q[others], ref.q[others], rtol=1e-11, atol=1e-12)


def test_which_options_it_takes():
    assert own_steps_apply(BATCH)
    assert not own_steps_apply(phadapt.solver_options("batch", dt0=None))
    assert not own_steps_apply(phadapt.solver_options("batch", fixed_step=0.01))
    clipped = eqx.tree_at(
        lambda o: o.stepsize_controller,
        BATCH,
        diffrax.PIDController(rtol=1e-6, atol=1e-8, dtmin=1e-6),
    )
    assert not own_steps_apply(clipped)
    implicit = SolverOptions(
        diffrax.Kvaerno5(), BATCH.stepsize_controller, BATCH.dt0, 100, BATCH.adjoint
    )
    assert not own_steps_apply(implicit)
    with pytest.raises(ValueError, match="explicit Runge-Kutta"):
        solve_own_steps(None, None, jnp.zeros((1, 2)), TS, jnp.zeros((1, 1)), options=implicit)


def _needs_vmap(system):
    """The paper's arm with a ``lax.cond`` in its mass matrix (same values): its
    right-hand side cannot run on lanes."""
    from phadapt._systems._models import PAPER_CONSTANTS, PAPER_PARAMETERS, planar_2r_damping

    mass = system.mass_matrix

    def mass_matrix(q, params):
        return jax.lax.cond(q[0] > 1e6, lambda: 2.0 * mass(q, params), lambda: mass(q, params))

    return phadapt.MechanicalSystem(
        mass_matrix=mass_matrix,
        damping=planar_2r_damping,
        dof=2,
        uncertain=PAPER_PARAMETERS,
        constants=PAPER_CONSTANTS,
    )


@pytest.mark.slow
def test_a_monte_carlo_takes_own_steps_where_the_lanes_apply(paper, monkeypatch):
    """The default Monte Carlo solves on lanes with each member's own steps (no
    ``diffeqsolve``); a right-hand side that needs vmap falls back to the vmapped solve
    (``diffeqsolve`` under vmap), with the same steps and numbers to rounding."""
    system, gains, trajectory = paper
    original, seen = diffrax.diffeqsolve, []

    def spy(*args, **kwargs):
        seen.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(diffrax, "diffeqsolve", spy)
    runs, solved_by_diffeqsolve = [], []
    for plant in (system, _needs_vmap(system)):
        seen.clear()
        law = phadapt.AdaptivePH(plant, trajectory, gains)
        runs.append(phadapt.monte_carlo(plant, law, 6, t1=2.0, num_save=5, progress=False))
        solved_by_diffeqsolve.append(bool(seen))
    own, vmapped = runs
    assert solved_by_diffeqsolve == [False, True]
    np.testing.assert_array_equal(own.status, 0)
    np.testing.assert_array_equal(own.num_steps, vmapped.num_steps)
    for name in ("ise", "qbar_final", "estimates_final", "peak_torque"):
        np.testing.assert_allclose(
            getattr(own, name), getattr(vmapped, name), rtol=1e-11, atol=1e-13, err_msg=name
        )


@pytest.mark.slow
def test_members_in_groups_take_the_same_steps(case):
    """Five members in loops of two (three groups, the last padded): the same steps and
    numbers as the vmapped solve, each member in its own place."""
    ref, sol = _vmapped(case, BATCH), _own(case, BATCH, members_per_loop=2)
    assert sol.q.shape == ref.q.shape
    np.testing.assert_array_equal(sol.num_steps, ref.num_steps)
    np.testing.assert_array_equal(sol.status, 0)
    for name in ("q", "zhat", "ise", "u"):
        np.testing.assert_allclose(
            getattr(sol, name), getattr(ref, name), rtol=1e-11, atol=1e-12, err_msg=name
        )
