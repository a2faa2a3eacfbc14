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
