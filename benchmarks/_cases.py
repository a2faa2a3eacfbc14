"""What is measured: the paper's case, the members every method gets, their tight
reference, and the n-link chain."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numba_rk4
import numpy as np
import scipy_loop
from scipy.integrate import solve_ivp

import phadapt


def paper_case():
    system = phadapt.planar_2r()
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    return system, controller


def members(system, controller, n, seed=0):
    """The first `n` members of ``monte_carlo(..., seed)``: ``x0 (n, 8)``, ``theta (n, 4)``."""
    key, sampler = jax.random.key(seed), phadapt.UniformSampler()
    draw = jax.vmap(lambda i: sampler(jax.random.fold_in(key, i), i, system, controller))
    sample = draw(jnp.arange(n))
    x0 = np.zeros((n, 8))
    x0[:, :2], x0[:, 2:4] = np.asarray(sample.q0), np.asarray(sample.p0)
    return x0, np.asarray(sample.theta)


def reference_finals(x0, theta, ts):
    """Each member's final state by scipy's DOP853 at rtol = atol = 1e-12 on the
    hand-written right-hand side: what every method's accuracy is checked against."""
    th_nom, _, kp, kd, ka = numba_rk4.paper_arguments()
    finals = []
    for x, th in zip(x0, theta, strict=True):
        sol = solve_ivp(
            scipy_loop.rhs,
            (ts[0], ts[-1]),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
            args=(th_nom, th, kp, kd, ka),
        )
        finals.append(sol.y[:, -1])
    return np.stack(finals)


class Reordered(eqx.Module):
    """Member ``i`` of the run is member ``order[i]`` of the default sampler's stream."""

    order: jax.Array
    key: jax.Array
    base: phadapt.UniformSampler

    def __init__(self, order, seed=0):
        self.order, self.key = jnp.asarray(order), jax.random.key(seed)
        self.base = phadapt.UniformSampler()

    def __call__(self, key, index, system, controller):
        j = self.order[index]
        return self.base(jax.random.fold_in(self.key, j), j, system, controller)


def chain_case(k, scale_ka=True, recursive=None):
    """The k-link chain with the paper's per-joint gains (kp 20, kd 10, ka 3 per mass,
    10 per damper) and ``q_d,i = sin t`` on every joint.

    With `scale_ka` the adaptation gains are multiplied by ``(2 / k)^3`` (1 at k = 2):
    the regressor (31) grows with the squared lever arms and the inertia of the chain,
    so the unscaled ka makes the estimates swing wildly (k = 16: a mass estimate of -40
    within 0.5 s) and the closed loop needs ~74x the steps of k = 2 (44,000 at k = 16,
    past ``max_steps``). Exponent 3 was the best of 2, 3, 4 at k = 8 in steps and final
    error (benchmarks/NOTES.md). `recursive`: `planar_chain`'s (``None``: its default;
    ``True`` / ``False``: the recursions / the generic autodiff path, for the
    old-vs-new rows).
    """
    system = phadapt.planar_chain(k, recursive=recursive)
    scale = (2.0 / k) ** 3 if scale_ka else 1.0
    gains = phadapt.Gains.diagonal(
        [20.0] * k, [10.0] * k, [3.0 * scale] * k + [10.0 * scale] * k
    )
    trajectory = phadapt.Sinusoid(np.ones(k), np.ones(k))
    return system, phadapt.AdaptivePH(system, trajectory, gains)
