"""Baseline (b): a hand-written numba RK4 of the paper's 2R adaptive closed loop.

Everything is derived by hand (no autodiff), in scalars, for link constants equal to one
(METHOD.md eq. (41); the same formulas as ``tests/helpers.py``):

- ``M(q)`` of eq. (41), solved by Cramer's rule for ``q' = M^{-1} p``;
- ``dH/dq = (0, m2 sin(q2) v1 (v1 + v2))`` at ``v = q'``;
- the regressor ``Delta`` of eq. (31), columns ``(m1, m2, d1, d2)``;
- the adaptive input (33) ``u = M0 qd'' - Kp qbar - Kd ybar + Delta (nominal + zhat)``
  (at ``m1 = m2 = 0`` the unit link inertias leave ``M0 = [[2, 1], [1, 1]]``) and the
  adaptation law (34) ``zhat' = -Ka Delta^T ybar``.

The batch runs in parallel over the CPU cores with ``numba.prange``; each member is a
fixed-step classical RK4 over the 8 states ``[q, p, zhat]``, saving at every
``save_every``-th step. This is the practical speed limit of the CPU for this model.

Run ``python benchmarks/numba_rk4.py`` for a quick self-check against scipy.
"""

import math

import numba
import numpy as np

NUM_STATES = 8


@numba.njit(cache=True, inline="always")
def velocity_2r(q2, p1, p2, th_real):
    """``q' = M(q)^{-1} p`` with the real parameters (Cramer) and ``dH/dq_2``, eq. (41)."""
    m1r, m2r = th_real[0], th_real[1]
    s, c = math.sin(q2), math.cos(q2)
    a2 = m2r + 1.0
    m11 = m1r + m2r + 1.0 + a2 + 2.0 * m2r * c
    m12 = a2 + m2r * c
    det = m11 * a2 - m12 * m12
    v1 = (a2 * p1 - m12 * p2) / det
    v2 = (m11 * p2 - m12 * p1) / det
    return v1, v2, m2r * s * v1 * (v1 + v2)


@numba.njit(cache=True, fastmath=False, inline="always")
def rhs_2r(t, x, out, th_nom, th_real, kp, kd, ka):
    """Closed-loop right-hand side (12)-(13) + (33)-(34), written into ``out``."""
    q1, q2, p1, p2 = x[0], x[1], x[2], x[3]
    d1r, d2r = th_real[2], th_real[3]
    s, c = math.sin(q2), math.cos(q2)
    # Plant: M(q) with the real parameters, q' = M^{-1} p (Cramer), dH/dq.
    v1, v2, dhdq2 = velocity_2r(q2, p1, p2, th_real)
    # Desired motion qd = (sin t, sin t).
    st, ct = math.sin(t), math.cos(t)
    qb1, qb2 = q1 - st, q2 - st
    yb1, yb2 = v1 - ct, v2 - ct
    w1 = w2 = ct
    a1_ = a2_ = -st
    # Regressor Delta (31): columns m1, m2, d1, d2 (h_m1 = (a1, 0), h_d1 = (w1, 0), ...).
    h21 = (
        (2.0 + 2.0 * c) * a1_
        + (1.0 + c) * a2_
        - s * w2 * (w1 + 0.5 * w2)
        - s * w2 * (v1 + 0.5 * v2)
    )
    h22 = (1.0 + c) * a1_ + a2_ + s * w1 * (w1 + w2) - 0.5 * s * w1 * w2 - 0.5 * s * w2 * v1
    # Estimates theta_hat = nominal + zhat.
    t1 = th_nom[0] + x[4]
    t2 = th_nom[1] + x[5]
    t3 = th_nom[2] + x[6]
    t4 = th_nom[3] + x[7]
    u1 = (
        2.0 * a1_
        + a2_
        - kp[0, 0] * qb1
        - kp[0, 1] * qb2
        - kd[0, 0] * yb1
        - kd[0, 1] * yb2
        + a1_ * t1
        + h21 * t2
        + w1 * t3
    )
    u2 = (
        a1_
        + a2_
        - kp[1, 0] * qb1
        - kp[1, 1] * qb2
        - kd[1, 0] * yb1
        - kd[1, 1] * yb2
        + h22 * t2
        + w2 * t4
    )
    out[0] = v1
    out[1] = v2
    out[2] = -d1r * v1 + u1
    out[3] = -dhdq2 - d2r * v2 + u2
    # Delta^T ybar, then zhat' = -Ka Delta^T ybar.
    g1 = a1_ * yb1
    g2 = h21 * yb1 + h22 * yb2
    g3 = w1 * yb1
    g4 = w2 * yb2
    for i in range(4):
        out[4 + i] = -(ka[i, 0] * g1 + ka[i, 1] * g2 + ka[i, 2] * g3 + ka[i, 3] * g4)


@numba.njit(cache=True)
def _rk4_member(x0, t0, h, num_steps, save_every, th_nom, th_real, kp, kd, ka, out):
    n = NUM_STATES
    x = x0.copy()
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    tmp = np.empty(n)
    out[0, :] = x
    j = 1
    for step in range(num_steps):
        t = t0 + step * h
        rhs_2r(t, x, k1, th_nom, th_real, kp, kd, ka)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * h * k1[i]
        rhs_2r(t + 0.5 * h, tmp, k2, th_nom, th_real, kp, kd, ka)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * h * k2[i]
        rhs_2r(t + 0.5 * h, tmp, k3, th_nom, th_real, kp, kd, ka)
        for i in range(n):
            tmp[i] = x[i] + h * k3[i]
        rhs_2r(t + h, tmp, k4, th_nom, th_real, kp, kd, ka)
        for i in range(n):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if (step + 1) % save_every == 0:
            out[j, :] = x
            j += 1


@numba.njit(cache=True, parallel=True)
def rk4_batch(x0s, t0, h, num_steps, save_every, th_nom, th_reals, kp, kd, ka):
    """RK4 for every row of ``x0s`` (shape ``(N, 8)``) with the real parameters of the
    same row of ``th_reals`` (``(N, 4)``); returns ``(N, saves, 8)``."""
    n_members = x0s.shape[0]
    num_save = num_steps // save_every + 1
    out = np.empty((n_members, num_save, NUM_STATES))
    for b in numba.prange(n_members):
        _rk4_member(
            x0s[b], t0, h, num_steps, save_every, th_nom, th_reals[b], kp, kd, ka, out[b]
        )
    return out


@numba.njit(cache=True, inline="always")
def plant_2r(x, u1, u2, out, th_real):
    """The plant (12)-(13) alone, ``out = (q', p')`` under the held torque ``u``."""
    v1, v2, dhdq2 = velocity_2r(x[1], x[2], x[3], th_real)
    out[0] = v1
    out[1] = v2
    out[2] = -th_real[2] * v1 + u1
    out[3] = -dhdq2 - th_real[3] * v2 + u2


@numba.njit(cache=True)
def _sampled_member(x0, t0, h, num_samples, save_every, th_nom, th_real, kp, kd, ka, out):
    """Sampled-data twin of `_rk4_member` (phadapt's `Deployment(sample_rate=1/h)` with
    ideal sensors): at each ``t_k`` the law (33)-(34) from the exact state, ``u`` held,
    one RK4 step of the plant, forward Euler of ``zhat``."""
    x = x0.copy()
    full = np.empty(NUM_STATES)
    k1 = np.empty(4)
    k2 = np.empty(4)
    k3 = np.empty(4)
    k4 = np.empty(4)
    tmp = np.empty(4)
    out[0, :] = x
    j = 1
    for step in range(num_samples):
        t = t0 + step * h
        rhs_2r(t, x, full, th_nom, th_real, kp, kd, ka)
        plant_2r(x, 0.0, 0.0, k1, th_real)
        u1, u2 = full[2] - k1[2], full[3] - k1[3]
        plant_2r(x, u1, u2, k1, th_real)
        for i in range(4):
            tmp[i] = x[i] + 0.5 * h * k1[i]
        plant_2r(tmp, u1, u2, k2, th_real)
        for i in range(4):
            tmp[i] = x[i] + 0.5 * h * k2[i]
        plant_2r(tmp, u1, u2, k3, th_real)
        for i in range(4):
            tmp[i] = x[i] + h * k3[i]
        plant_2r(tmp, u1, u2, k4, th_real)
        for i in range(4):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(4, NUM_STATES):
            x[i] += h * full[i]
        if (step + 1) % save_every == 0:
            out[j, :] = x
            j += 1


@numba.njit(cache=True, parallel=True)
def sampled_batch(x0s, t0, h, num_samples, save_every, th_nom, th_reals, kp, kd, ka):
    """`_sampled_member` for every row of ``x0s``; returns ``(N, saves, 8)``."""
    n_members = x0s.shape[0]
    num_save = num_samples // save_every + 1
    out = np.empty((n_members, num_save, NUM_STATES))
    for b in numba.prange(n_members):
        _sampled_member(
            x0s[b], t0, h, num_samples, save_every, th_nom, th_reals[b], kp, kd, ka, out[b]
        )
    return out


@numba.njit(cache=True)
def rhs_loop(num_calls, x, th_nom, th_real, kp, kd, ka):
    """``num_calls`` right-hand-side evaluations in a row (for ns-per-evaluation)."""
    out = np.empty(NUM_STATES)
    acc = 0.0
    for i in range(num_calls):
        x[0] += 1e-12
        rhs_2r(1e-3 * i, x, out, th_nom, th_real, kp, kd, ka)
        acc += out[3]
    return acc


def paper_arguments():
    """``(th_nom, th_real, kp, kd, ka)`` of the paper's Sec. IV case."""
    return (
        np.array([1.2, 1.2, 0.0, 0.0]),
        np.array([1.0, 1.0, 1.0, 1.0]),
        np.diag([20.0, 20.0]),
        np.diag([10.0, 10.0]),
        np.diag([3.0, 3.0, 10.0, 10.0]),
    )


def main():
    import time

    from scipy.integrate import solve_ivp

    args = paper_arguments()
    x0 = np.zeros((4, NUM_STATES))
    x0[:, 0] = np.linspace(-0.3, 0.3, 4)

    def rhs(t, x):
        out = np.empty(NUM_STATES)
        rhs_2r(t, x, out, *args)
        return out

    th_nom, th_real, kp, kd, ka = args
    th_reals = np.tile(th_real, (4, 1))
    ys = rk4_batch(x0, 0.0, 0.01, 4000, 4000, th_nom, th_reals, kp, kd, ka)
    for b in range(4):
        ref = solve_ivp(rhs, (0, 40), x0[b], method="DOP853", rtol=1e-12, atol=1e-12)
        print(
            f"member {b}: |RK4(h=0.01) - DOP853| = {np.max(np.abs(ys[b, -1] - ref.y[:, -1])):.2e}"
        )
    start = time.perf_counter()
    rhs_loop(10_000_000, np.zeros(NUM_STATES), *args)
    print(f"{(time.perf_counter() - start) / 1e7 * 1e9:.1f} ns per rhs (first call incl. jit)")


if __name__ == "__main__":
    main()
