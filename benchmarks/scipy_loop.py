"""Baseline (a): what a user writes today, a Python loop of scipy ``solve_ivp`` calls.

The right-hand side is the hand-derived 2R closed loop (plant (12)-(13), adaptive law
(33)-(34)) in plain numpy, as in ``tests/helpers.py``: the mass matrix (41), its
derivative in ``q2``, the regressor (31) and the input. One ``solve_ivp(RK45, rtol=1e-6,
atol=1e-8)`` per member (atol 1e-8 keeps the final error within 1e-6 of a tight
reference; at scipy's default atol 1e-6 it is ~1.6e-6).

Run ``python benchmarks/scipy_loop.py`` for the time of one paper-case trajectory.
"""

import time

import numpy as np
from scipy.integrate import solve_ivp

M0 = np.array([[2.0, 1.0], [1.0, 1.0]])  # M(q) at m1 = m2 = 0 (unit link inertias)


def regressor(q, y, w, a):
    """Delta of eq. (31) for link constants one; columns (m1, m2, d1, d2)."""
    s, c = np.sin(q[1]), np.cos(q[1])
    h_m2 = np.array(
        [
            (2 + 2 * c) * a[0]
            + (1 + c) * a[1]
            - s * w[1] * (w[0] + w[1] / 2)
            - s * w[1] * (y[0] + y[1] / 2),
            (1 + c) * a[0]
            + a[1]
            + s * w[0] * (w[0] + w[1])
            - 0.5 * s * w[0] * w[1]
            - 0.5 * s * w[1] * y[0],
        ]
    )
    return np.array([[a[0], h_m2[0], w[0], 0.0], [0.0, h_m2[1], 0.0, w[1]]])


def rhs(t, x, th_nom, th_real, kp, kd, ka):
    """The 8-state closed loop ``[q, p, zhat]`` of the paper's Sec. IV."""
    q, p, zhat = x[:2], x[2:4], x[4:8]
    m1, m2, d1, d2 = th_real
    c, s = np.cos(q[1]), np.sin(q[1])
    a2 = m2 + 1.0
    mass = np.array([[m1 + m2 + 1.0 + a2 + 2 * m2 * c, a2 + m2 * c], [a2 + m2 * c, a2]])
    qdot = np.linalg.solve(mass, p)
    dmass = np.array([[-2 * m2 * s, -m2 * s], [-m2 * s, 0.0]])
    dhdq = np.array([0.0, -0.5 * qdot @ dmass @ qdot])
    qd = np.full(2, np.sin(t))
    w, a = np.full(2, np.cos(t)), np.full(2, -np.sin(t))
    delta = regressor(q, qdot, w, a)
    u = M0 @ a - kp @ (q - qd) - kd @ (qdot - w) + delta @ (th_nom + zhat)
    pdot = -dhdq - np.array([d1, d2]) * qdot + u
    zdot = -ka @ delta.T @ (qdot - w)
    return np.concatenate([qdot, pdot, zdot])


def solve_loop(x0s, th_reals, ts, th_nom, kp, kd, ka, method="RK45", rtol=1e-6, atol=1e-8):
    """One ``solve_ivp`` per row; returns ``(N, len(ts), 8)`` and the mean ``nfev``."""
    out, nfev = [], []
    for x0, th_real in zip(x0s, th_reals, strict=True):
        sol = solve_ivp(
            rhs,
            (ts[0], ts[-1]),
            x0,
            method=method,
            t_eval=ts,
            rtol=rtol,
            atol=atol,
            args=(th_nom, th_real, kp, kd, ka),
        )
        if not sol.success:
            raise RuntimeError(sol.message)
        out.append(sol.y.T)
        nfev.append(sol.nfev)
    return np.stack(out), float(np.mean(nfev))


def main():
    from numba_rk4 import paper_arguments

    th_nom, th_real, kp, kd, ka = paper_arguments()
    ts = np.linspace(0.0, 40.0, 41)
    start = time.perf_counter()
    _, nfev = solve_loop(np.zeros((1, 8)), th_real[None], ts, th_nom, kp, kd, ka)
    print(f"one trajectory: {time.perf_counter() - start:.3f} s, {nfev:.0f} evaluations")


if __name__ == "__main__":
    main()
