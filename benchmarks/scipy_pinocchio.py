"""Baseline for the Panda: scipy ``solve_ivp`` over a Pinocchio right-hand side.

What a robotics user writes without phadapt: the same plant and the same adaptive law
(33)-(34) on the 7-DoF Panda (fingers locked at 0.02 m, flange ``panda_link8``) with the
10 payload parameters unknown (nominal 0), each right-hand side calling Pinocchio's C++
``crba``, ``computeCoriolisMatrix`` and ``computeGeneralizedGravity``:

- plant: ``q' = M^{-1} p``, ``p' = C(q, q')^T q' - g(q) - D q' + u`` (``dH/dq`` at fixed
  ``p`` is ``-C^T q' + g`` for Pinocchio's Christoffel-consistent ``C``);
- law (30) at ``theta``: ``u = M qd'' + C(q, qd') qd' + 1/2 (C + C^T)(q, qd') ybar
  + D qd' + g - Kp qbar - Kd ybar`` (the PH input, rewritten with ``M'[v] = C + C^T``);
- ``u`` is linear in the payload parameters, so ``Delta`` (eq. (31)) is 10 differences of
  ``u`` on models whose payload is the real one plus a unit step in one parameter, and
  ``u(theta_hat) = u(real) + Delta (theta_hat - real)``; ``zhat' = -Ka Delta^T ybar``.

One ``solve_ivp(RK45)`` per member. ``check(...)`` compares the right-hand side with
phadapt's at random states (``python benchmarks/scipy_pinocchio.py``).
"""

import time

import numpy as np
import pinocchio as pin
from scipy.integrate import solve_ivp

from phadapt.robots import from_com, robot_path, robot_spec


def _models(payload_params):
    """Pinocchio's reduced Panda with the payload ``pi`` (payload frame = flange)."""
    spec = robot_spec("panda")
    full = pin.buildModelFromUrdf(robot_path(spec.urdf))
    reference = pin.neutral(full)
    ids = [full.getJointId(n) for n in spec.locked_joints]
    for name, value in spec.locked_joints.items():
        reference[full.idx_qs[full.getJointId(name)]] = value
    model = pin.buildReducedModel(full, ids, reference)
    frame = model.frames[model.getFrameId(spec.tip_link)]
    model.appendBodyToJoint(
        frame.parentJoint,
        pin.Inertia.FromDynamicParameters(np.asarray(payload_params)),
        frame.placement,
    )
    return model


class PinocchioLoop:
    """The closed loop on Pinocchio (module docstring)."""

    def __init__(self, real_payload, home, amplitude, frequency, kp, kd, ka, nominal=None):
        self.real = np.asarray(real_payload, float)
        self.nominal = np.zeros(10) if nominal is None else np.asarray(nominal, float)
        self.models = [_models(self.real)] + [_models(self.real + e) for e in np.eye(10)]
        self.datas = [m.createData() for m in self.models]
        self.home, self.amp, self.freq = (
            np.asarray(a, float) for a in (home, amplitude, frequency)
        )
        self.kp, self.kd, self.ka = (np.asarray(g, float) for g in (kp, kd, ka))

    def reference(self, t):
        s, c = np.sin(self.freq * t), np.cos(self.freq * t)
        return self.home + self.amp * s, self.amp * self.freq * c, -self.amp * self.freq**2 * s

    def _law_terms(self, model, data, q, qd1, qd2, ybar):
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        c = pin.computeCoriolisMatrix(model, data, q, qd1)
        g = pin.computeGeneralizedGravity(model, data, q)
        return mass @ qd2 + c @ qd1 + 0.5 * (c + c.T) @ ybar + g, mass

    def _law(self, t, q, qdot, zhat):
        """``(u, Delta)`` of (33) and (31) at the state, ``qdot`` the plant's velocity."""
        qd, qd1, qd2 = self.reference(t)
        real, data = self.models[0], self.datas[0]
        ybar = qdot - qd1
        u_real, _ = self._law_terms(real, data, q, qd1, qd2, ybar)
        delta = np.empty((7, 10))
        for i in range(10):
            u_i, _ = self._law_terms(self.models[i + 1], self.datas[i + 1], q, qd1, qd2, ybar)
            delta[:, i] = u_i - u_real
        theta_hat = self.nominal + zhat
        u = u_real + delta @ (theta_hat - self.real) - self.kp * (q - qd) - self.kd * ybar
        return u, delta, ybar

    def _velocity(self, q, p):
        real, data = self.models[0], self.datas[0]
        mass = pin.crba(real, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        return np.linalg.solve(mass, p)

    def rhs(self, t, x):
        q, p, zhat = x[:7], x[7:14], x[14:24]
        real, data = self.models[0], self.datas[0]
        qdot = self._velocity(q, p)
        c_plant = pin.computeCoriolisMatrix(real, data, q, qdot)
        g = pin.computeGeneralizedGravity(real, data, q).copy()
        u, delta, ybar = self._law(t, q, qdot, zhat)
        pdot = c_plant.T @ qdot - g + u
        return np.concatenate([qdot, pdot, -self.ka * (delta.T @ ybar)])

    def inputs(self, ts, ys):
        """The input (33) at each saved ``(ts[j], ys[:, j])``: what torque percentiles
        against the joint limits need beside the states ``solve`` returns."""
        out = np.empty((len(ts), 7))
        for j, t in enumerate(ts):
            x = ys[:, j]
            q = x[:7]
            out[j] = self._law(t, q, self._velocity(q, x[7:14]), x[14:24])[0]
        return out

    def solve(self, x0, ts, rtol=1e-6, atol=1e-8):
        return solve_ivp(self.rhs, (ts[0], ts[-1]), x0, t_eval=ts, rtol=rtol, atol=atol)


def rnea_crba_time(repeats=2000):
    """Seconds for one ``crba + rnea`` on the Panda (the C++ floor of one right-hand side)."""
    model = _models(from_com(1.5, (0.02, -0.03, 0.06)))
    data = model.createData()
    rng = np.random.default_rng(0)
    q, v, a = rng.normal(size=(3, 7))
    start = time.perf_counter()
    for _ in range(repeats):
        pin.crba(model, data, q)
        pin.rnea(model, data, q, v, a)
    return (time.perf_counter() - start) / repeats


def from_case(case):
    """The `PinocchioLoop` of phadapt's ``case("panda")`` (same payload, gains, motion)."""
    spec = robot_spec("panda")
    g = case.gains
    return PinocchioLoop(
        case.system.real,
        spec.home,
        spec.amplitude,
        spec.frequency,
        np.diag(np.asarray(g.kp)),
        np.diag(np.asarray(g.kd)),
        np.diag(np.asarray(g.ka)),
        nominal=case.system.nominal,
    )


def check(n=3, seed=0):
    """Max relative difference of the right-hand side against phadapt's at random states."""
    import jax.numpy as jnp

    import phadapt

    c = phadapt.case("panda")
    controller = phadapt.AdaptivePH(c.system, c.trajectory, c.gains)
    loop = from_case(c)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n):
        x = np.concatenate([loop.home + 0.3 * rng.normal(size=7), rng.normal(size=17)])
        t = float(rng.uniform(0, 5))
        mine = np.asarray(
            phadapt.vector_field(
                t, jnp.asarray(np.concatenate([x, np.zeros(3)])), (c.system, controller)
            )
        )
        theirs = loop.rhs(t, x)
        worst = max(worst, float(np.max(np.abs(mine[:24] - theirs)) / np.max(np.abs(theirs))))
    return worst


if __name__ == "__main__":
    print(f"right-hand side vs phadapt: max relative difference {check():.2e}")
    print(f"Pinocchio crba + rnea: {rnea_crba_time() * 1e6:.2f} us")
