"""What is kept of each member: metrics reduced inside the compiled solve."""

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, Float, Int, ParamVector, Scalar, Vector
from .._sim import ClosedLoopSolution, Status
from ._samplers import Sample


class Metrics(eqx.Module):
    """Per-member results, computed inside the compiled chunk (leading axis: members).

    **Fields:**

    - inputs: `q0`, `p0`, `params_real` (columns: the system's `parameter_names`);
    - `status` (a `phadapt.Status` code), `num_steps`;
    - `qbar_final` (k), `qbar_final_norm`, `qbar_max` (max of ``||qbar||`` over the save
      times), `settling_time` (`settling_time`);
    - `ise` (``int ||qbar||^2``), `ybar_l2_squared` (``int ||ybar||^2``),
      `control_effort` (``int ||u||^2``; the integrals come from in-ODE accumulators);
    - `lyapunov_initial` (H(0), eq. (36)), `l2_bound` (``H(0) / lambda_min(D + Kd)``,
      eq. (45)), `energy_residual` (max over the save times of ``|dH/dt + ybar^T (D + Kd)
      ybar|``, eq. (38));
    - `estimates_final`, `parameter_error_final` (estimate - real);
    - `peak_torque` (``max_t max_i |u_i|`` over the save times), `lyapunov_max_increase`
      (the largest rise of the controller's Lyapunov function between save times, relative
      to its initial value);
    - `saturation_fraction` (k: per joint, the fraction of samples at the torque limit
      under a `Deployment`, else 0), `estimate_error_max` (``max_t ||theta_hat -
      theta_real||`` over the save times);
    - `qbar_norm` (``||qbar||`` at the save times; float32 on the host, for envelopes
      only).
    """

    # inputs and outcome
    q0: Vector
    p0: Vector
    params_real: ParamVector
    status: Int[Array, ""]
    num_steps: Int[Array, ""]
    # tracking
    qbar_final: Vector
    qbar_final_norm: Scalar
    qbar_max: Scalar
    settling_time: Scalar
    qbar_norm: Float[Array, " t"]
    # integrals accumulated in the ODE
    ise: Scalar
    ybar_l2_squared: Scalar
    control_effort: Scalar
    # the certificate: H(0) (36), the bound (45), the balance (38)
    lyapunov_initial: Scalar
    l2_bound: Scalar
    energy_residual: Scalar
    lyapunov_max_increase: Scalar
    # estimates
    estimates_final: ParamVector
    parameter_error_final: ParamVector
    estimate_error_max: Scalar
    # actuation
    peak_torque: Scalar
    saturation_fraction: Vector


def settling_time(ts, error_norm, tol):
    """The time after which ``error_norm`` stays at or below `tol`, from samples at `ts`.

    The last up-crossing is located by linear interpolation between the last sample above
    `tol` and the next one.

    **Arguments:**

    - `ts`: the sample times, shape ``(t,)``.
    - `error_norm`: ``||qbar||`` at `ts`, shape ``(t,)``.
    - `tol`: the tolerance [rad].

    **Returns:** a scalar: ``ts[0]`` if no sample exceeds `tol`, ``inf`` if the last does.
    """
    above = error_norm > tol
    num = ts.shape[0]
    last = num - 1 - jnp.argmax(above[::-1])
    nxt = jnp.minimum(last + 1, num - 1)
    e0, e1 = error_norm[last], error_norm[nxt]
    frac = jnp.clip((e0 - tol) / jnp.where(e0 > e1, e0 - e1, 1.0), 0.0, 1.0)
    crossing = ts[last] + frac * (ts[nxt] - ts[last])
    crossing = jnp.where(last == num - 1, jnp.inf, crossing)
    return jnp.where(jnp.any(above), crossing, ts[0])


def member_metrics(
    sol: ClosedLoopSolution, sample: Sample, safe: Sample, finite, tol
) -> Metrics:
    norm = jnp.linalg.norm(sol.qbar, axis=1)
    status = jnp.where(finite, sol.status, Status.NON_FINITE).astype(jnp.int32)
    return Metrics(
        q0=sample.q0,
        p0=sample.p0,
        params_real=sample.theta,
        status=status,
        num_steps=sol.num_steps,
        qbar_final=sol.qbar[-1],
        qbar_final_norm=norm[-1],
        qbar_max=jnp.max(norm),
        settling_time=settling_time(sol.ts, norm, tol),
        ise=sol.ise[-1],
        ybar_l2_squared=sol.ybar_l2_squared[-1],
        control_effort=sol.control_effort[-1],
        lyapunov_initial=sol.lyapunov[0],
        l2_bound=sol.l2_bound,
        energy_residual=jnp.max(jnp.abs(sol.energy_residual)),
        estimates_final=sol.estimates[-1],
        parameter_error_final=sol.estimates[-1] - safe.theta,
        peak_torque=jnp.max(jnp.abs(sol.u)),
        lyapunov_max_increase=jnp.max(jnp.diff(sol.lyapunov)) / sol.lyapunov[0],
        saturation_fraction=sol.saturation_fraction,
        estimate_error_max=jnp.max(jnp.linalg.norm(sol.estimates - safe.theta, axis=1)),
        qbar_norm=norm,
    )
