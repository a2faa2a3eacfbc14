"""Hand-derived formulas for the paper's 2R arm (METHOD.md eq. (41), (30), (31)), and the
small tools the tests of run folders, checkpoints and resume share.

The formulas are written out by hand with numpy and no autodiff, as an independent
reference for phadapt's autodiff-based terms. Link constants are all one.
"""

import json
import os
import pathlib

import numpy as np

from phadapt._tuning import TuningCost, TuningProblem


def mass_2r(q, m1, m2):
    c = np.cos(q[1])
    a1 = m1 + m2 + 1.0
    a2 = m2 + 1.0
    b = m2
    return np.array([[a1 + a2 + 2 * b * c, a2 + b * c], [a2 + b * c, a2]])


def dmass_dq2_2r(q, m2):
    s = np.sin(q[1])
    return np.array([[-2 * m2 * s, -m2 * s], [-m2 * s, 0.0]])


def regressor_2r(q, y, w, a):
    """Delta of eq. (31), columns (m1, m2, d1, d2); w = qd', a = qd''."""
    s, c = np.sin(q[1]), np.cos(q[1])
    h_m1 = np.array([a[0], 0.0])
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
    h_d1 = np.array([w[0], 0.0])
    h_d2 = np.array([0.0, w[1]])
    return np.stack([h_m1, h_m2, h_d1, h_d2], axis=1)


def regressor_free_input_2r(q, y, w, a, qd, kp, kd):
    """The parameter-free part u(theta = 0) of (30): at m1 = m2 = 0 (unit inertias)
    M = [[2, 1], [1, 1]] is constant, so only M0 qd'' and the PD terms remain."""
    m0 = np.array([[2.0, 1.0], [1.0, 1.0]])
    return m0 @ a - kp @ (q - qd) - kd @ (y - w)


def input_2r(theta, q, y, t, kp, kd):
    """The tracking input (30) for the paper's sinusoid, by hand."""
    qd, w, a = np.sin([t, t]), np.cos([t, t]), -np.sin([t, t])
    return regressor_free_input_2r(q, y, w, a, qd, kp, kd) + regressor_2r(q, y, w, a) @ theta


def closed_loop_rhs_2r(t, x, theta_nominal, theta_real, kp, kd, ka, adaptive=True):
    """Hand-written right-hand side of plant (12)-(13) + laws (33)-(34) for the 2R arm."""
    q, p, zhat = x[:2], x[2:4], x[4:8]
    m1, m2, d1, d2 = theta_real
    mass = mass_2r(q, m1, m2)
    qdot = np.linalg.solve(mass, p)
    dhdq = np.array([0.0, -0.5 * qdot @ dmass_dq2_2r(q, m2) @ qdot])
    w, a = np.cos([t, t]), -np.sin([t, t])
    delta = regressor_2r(q, qdot, w, a)
    if not adaptive:
        zhat = np.zeros(4)
    u = input_2r(theta_nominal + zhat, q, qdot, t, kp, kd)
    pdot = -dhdq - np.diag([d1, d2]) @ qdot + u
    zdot = -ka @ delta.T @ (qdot - w) if adaptive else np.zeros(4)
    return np.concatenate([qdot, pdot, zdot])


def robot_path(relative: str) -> str:
    """A URDF shipped by the example-robot-data wheel (the library's lookup)."""
    from phadapt._robots import robot_path as library_robot_path

    return library_robot_path(relative)


def check_jit(fn):
    """``jax.jit(fn)`` compiled for a few evaluations (LLVM unoptimised, as phadapt's
    own checks): a test's compile is most of its time, and the values are the same."""
    import jax

    from phadapt._compile import one_shot_compiler_options

    return jax.jit(fn, compiler_options=one_shot_compiler_options())


# -- kills, strict JSON and a tiny tuning run: run folders, checkpoints, resume ------------


def strict_json(path):
    """The JSON of `path`, refusing Infinity and NaN (not JSON)."""

    def refuse(name):
        raise ValueError(f"{path} holds {name}, which is not JSON")

    return json.loads(pathlib.Path(path).read_text(), parse_constant=refuse)


class Killed(BaseException):
    """A kill, simulated: nothing catches it (as nothing survives SIGKILL)."""


def kill_at(monkeypatch, k, names=("replace", "rename")):
    """Make the k-th file rename (os.replace / os.rename: how every write becomes visible)
    raise `Killed`; returns the call counter."""
    calls = {"n": 0}
    for name in names:
        real = getattr(os, name)

        def faulty(*args, _real=real, **kwargs):
            calls["n"] += 1
            if calls["n"] == k:
                raise Killed
            return _real(*args, **kwargs)

        monkeypatch.setattr(os, name, faulty)
    return calls


# A tuning run small enough to kill and resume in a test.
TINY = TuningCost(horizon=1.0)
TINY_PROBLEM = TuningProblem(train_batch=2, heldout_batch=2, cost=TINY)
TUNE = dict(problem=TINY_PROBLEM, progress=False, checkpoint_every=1)
