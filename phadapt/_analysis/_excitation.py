"""Persistent excitation of the regressor along a trajectory.

Theorem 3 gives ``qbar, ybar -> 0``; the estimates converge to the real parameters only
if the regressor ``Delta`` of eq. (31) is persistently exciting: for some window ``T``
and level ``alpha > 0``, for all ``t``::

    W(t) = int_{t-T}^{t} Delta(q, y, s)^T Delta(q, y, s) ds  >=  alpha I.

`excitation` evaluates ``lambda_min(W(t))`` on a uniform time grid (trapezoid rule). A
level near zero names parameter directions that the motion does not reveal: along those
the adaptive law has nothing to learn from and the estimates stall. A constant reference
on the horizontal 2R arm gives ``Delta = 0`` on the desired motion (``alpha = 0``); the
paper's sinusoid excites all four parameters; a slower sinusoid excites the masses
(through ``q_d''``) far less, see `phadapt.paper.excitation_study`.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._controllers import AbstractTrajectory, Gains, regressor
from .._custom_types import Array, Float
from .._sim import ClosedLoopSolution
from .._systems import MechanicalSystem

#: ``regressor_fn(t, q, y) -> (k, m)``; default: the paper's Delta of eq. (31).
RegressorFn = Callable[[Array, Array, Array], Array]


class Excitation(eqx.Module):
    """Persistent excitation of a regressor over a sliding window of length ``T``.

    **Fields:**

    - `ts`: the window end times (``ts[0] = t0 + window``).
    - `lambda_min`, `lambda_max`: the extreme eigenvalues of
      ``W(t) = int_{t-T}^t Delta^T Delta`` at `ts`.
    - `gram`: ``W`` at the last time.
    - `window`: ``T``.
    """

    ts: Float[Array, " n"]
    lambda_min: Float[Array, " n"]
    lambda_max: Float[Array, " n"]
    gram: Float[Array, "m m"]
    window: float = eqx.field(static=True)

    @property
    def level(self):
        """``alpha = min_t lambda_min(W(t))``: the persistent-excitation level."""
        return jnp.min(self.lambda_min)


def _window_steps(ts: np.ndarray, window: float) -> int:
    dt = np.diff(ts)
    if (
        ts.ndim != 1
        or ts.shape[0] < 2
        or not np.all(np.isfinite(ts))
        or not dt[0] > 0
        or not np.allclose(dt, dt[0], rtol=1e-9, atol=0)
    ):
        raise ValueError("`ts` must be a uniform, increasing 1-D time grid.")
    if not np.isfinite(window):
        raise ValueError(f"`window` must be finite, got {window}.")
    steps = int(round(window / dt[0]))
    if not 1 <= steps < ts.shape[0] or not np.isclose(steps * dt[0], window, rtol=1e-6):
        raise ValueError(
            f"`window` = {window} must be a positive multiple of the grid step {dt[0]:.6g} "
            f"and shorter than the span {ts[-1] - ts[0]:.6g}."
        )
    return steps


def excitation(
    system: MechanicalSystem,
    trajectory: AbstractTrajectory,
    gains: Gains,
    ts,
    q,
    y,
    window: float,
    regressor_fn: RegressorFn | None = None,
) -> Excitation:
    """Sliding-window excitation of the regressor along samples ``(ts, q, y)``.

    **Arguments:**

    - `system`, `trajectory`, `gains`: as `regressor`.
    - `ts`: uniform sample times.
    - `q`, `y`: configuration and velocity samples, shape ``(len(ts), k)``.
    - `window`: the window length ``T`` [s].
    - `regressor_fn`: ``(t, q, y) -> (k, m)``; default the paper's (31) (e.g. pass the
      Slotine-Li ``Y`` instead).

    **Returns:** an `Excitation`.

    **Raises:** `ValueError` if `ts` is not a uniform increasing grid, `q` or `y` is not
    ``(len(ts), k)``, or `window` is not a positive multiple of the grid step shorter
    than the span.
    """
    ts_np = np.asarray(ts, float)
    steps = _window_steps(ts_np, float(window))
    for name, samples in (("q", q), ("y", y)):
        if np.shape(samples) != (ts_np.shape[0], system.dof):
            raise ValueError(
                f"`{name}` must have shape (len(ts), dof) = ({ts_np.shape[0]}, {system.dof}), "
                f"got {np.shape(samples)}."
            )
    if regressor_fn is None:

        def regressor_fn(t, q_, y_):
            return regressor(system, trajectory, gains, t, q_, y_)

    return _excitation(jnp.asarray(ts_np), jnp.asarray(q), jnp.asarray(y), regressor_fn, steps)


def _excitation(ts, q, y, regressor_fn, steps) -> Excitation:
    deltas = jax.vmap(regressor_fn)(ts, q, y)  # (n, k, m)
    grams = jnp.einsum("nki,nkj->nij", deltas, deltas)
    dt = ts[1] - ts[0]
    increments = 0.5 * dt * (grams[1:] + grams[:-1])
    cumulative = jnp.concatenate([jnp.zeros_like(grams[:1]), jnp.cumsum(increments, 0)])
    windows = cumulative[steps:] - cumulative[:-steps]
    eig = jnp.linalg.eigvalsh(0.5 * (windows + jnp.swapaxes(windows, 1, 2)))
    return Excitation(
        ts=ts[steps:],
        lambda_min=eig[:, 0],
        lambda_max=eig[:, -1],
        gram=windows[-1],
        window=float(steps * (ts[1] - ts[0])),
    )


def desired_excitation(
    system: MechanicalSystem,
    trajectory: AbstractTrajectory,
    gains: Gains,
    *,
    window: float,
    t1: float,
    dt: float = 0.01,
    regressor_fn: RegressorFn | None = None,
) -> Excitation:
    """Excitation on the desired motion itself (``q = q_d``, ``y = q_d'``), where the
    closed loop ends up: the condition that decides parameter convergence.

    **Arguments:**

    - `system`, `trajectory`, `gains`: as `regressor`.
    - `window`: the window length ``T`` [s].
    - `t1`: the end time; `dt`: the sample spacing.
    - `regressor_fn`: as `excitation`.

    **Returns:** an `Excitation`.
    """
    ts = jnp.asarray(np.arange(int(round(t1 / dt)) + 1) * dt)
    qd, qd1, _ = jax.vmap(trajectory.derivatives)(ts)
    return excitation(system, trajectory, gains, ts, qd, qd1, window, regressor_fn)


def solution_excitation(
    system: MechanicalSystem, controller, sol: ClosedLoopSolution, window: float
) -> Excitation:
    """Excitation of the paper's Delta (31) along a closed-loop solution.

    **Arguments:**

    - `system`, `controller`: the closed loop that produced `sol`.
    - `sol`: a `ClosedLoopSolution` with uniform ``sol.ts``.
    - `window`: the window length ``T`` [s].

    **Returns:** an `Excitation`.
    """
    qd1 = jax.vmap(lambda t: controller.trajectory.derivatives(t)[1])(sol.ts)
    return excitation(
        system, controller.trajectory, controller.gains, sol.ts, sol.q, sol.ybar + qd1, window
    )
