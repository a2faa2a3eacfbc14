"""Sampled-data control: the controller on a computer at ``f_s`` with zero-order hold.

At ``t_k = t0 + k h`` (``h = 1 / f_s``) the controller reads the measured q (the
`Sensor`: noise, encoder quantisation), forms its velocity estimate, computes
``(u_k, zhat'_k) = controller.control(t_k, q_k, v_k, zhat_k)`` and updates its estimates
by **forward Euler at f_s with the held regressor**::

    zhat_{k+1} = project(zhat_k + h zhat'_k)

(``project`` clips onto a `Projection` box, identity otherwise): what runs on the robot.
The torque ``u_k`` (or ``u_{k - delay}``) is saturated (`Actuator`) and held on
``[t_k, t_{k+1})``, where the plant (real parameters, plus the `Disturbance` torque) is
integrated by classical RK4 with `Deployment.substeps` steps per sample: no step crosses
a sample instant. Everything is one `lax.scan` over save intervals holding a `lax.scan`
over their samples, batchable by vmap; each sample's arithmetic runs on batch-last lanes
under vmap (`lane_batched`).

As ``f_s`` grows, the loop with ideal sensors and actuators converges to the continuous
closed loop (`phadapt.solve`) at first order in ``h`` (tests/test_sampled.py).
"""

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete, is_integer, refuse_beyond_memory
from .._controllers import AbstractController, BlendedTrajectory
from .._custom_types import Array, Float
from .._systems import MechanicalSystem, smallest_eigenvalue
from ._closed_loop import (
    DIVERGENCE_BOUND,
    Observation,
    Status,
    _layout,
    _zhat_or_zeros,
    lyapunov_and_rate,
    solution_from_states,
)
from ._hardware import Actuator, Sensor, check_per_joint
from ._lanes import lane_batched

#: ``fold_in`` constant that separates a member's sensor/disturbance stream from the
#: draws of its sampler (both start from ``jax.random.fold_in(key, index)``).
NOISE_STREAM = 0x6E6F6973


def _python_int(value):
    """A NumPy integer as a Python int (a static field must hash and compare as one);
    anything else as it is, for `Deployment.__check_init__` to refuse."""
    return int(value) if is_integer(value) else value


class Deployment(eqx.Module):
    """How the controller is deployed: passed as ``deployment=`` to `simulate`,
    `monte_carlo`, `compare` and `tune` (``None``: the paper's continuous loop).

    With a `sample_rate` the controller runs on a computer at ``f_s`` with zero-order
    hold: at ``t_k = t0 + k h`` (``h = 1 / f_s``) it reads the `sensor`, computes
    ``u_k = u0 + Delta zhat_k`` (33) and updates its estimates by forward Euler with the
    held regressor, ``zhat_{k+1} = project(zhat_k + h zhat'_k)`` (34) (``project`` clips
    onto a `Projection` box, identity otherwise); ``u_k`` goes through the `actuator` and
    is held on ``[t_k, t_{k+1})`` while the plant (its real parameters, plus the
    disturbance torque) is integrated by classical RK4, `substeps` steps per sample, no
    step crossing a sample instant. With ideal sensors and actuators this converges to
    the continuous loop at first order in ``h``. A sampled loop reports
    ``balance = "none"``: the certificate (38) and the bound (45) are not claimed, and
    `ClosedLoopSolution.energy_residual` is the power (38) does not account for (input
    mismatch, disturbance), taken along the held-input flow.

    Without a `sample_rate` the loop is the continuous one (the solver of `options`),
    with at most trajectory initialization (`blend_time`).

    **Fields:**

    - `sample_rate`: ``f_s`` [Hz] of the controller (default ``None``: continuous
      control; then `sensor` and `actuator` must be ideal and `delay_samples` 0).
    - `delay_samples`: ``K``, the computation delay in samples (default 0): ``u_k`` is
      applied on ``[t_{k+K}, t_{k+K+1})``, with zero torque before.
    - `sensor`: a `Sensor` (default ``Sensor()``: exact q and q').
    - `actuator`: an `Actuator` (default ``Actuator()``: unlimited, no disturbance).
    - `substeps`: RK4 steps of the plant per sample (default 1).
    - `blend_time`: ``T`` [s], trajectory initialization: each member tracks
      ``BlendedTrajectory(q_d, q(0), q'(0), T)``, which starts at its own initial state
      (``qbar(0) = ybar(0) = 0``) and equals ``q_d`` from ``t = T`` on (default ``None``:
      off, the paper's law tracks ``q_d`` itself). An array field: a new blend time does
      not recompile.
    - `samples_per_save`: set by `on_grid` from the save times (leave it ``None``).

    `sample_rate`, `delay_samples`, `substeps` and the sensor's and actuator's kinds are
    static (a new value compiles anew); the amplitudes are arrays. The save times must be
    equally spaced from the start, a whole number of samples apart
    (``(t1 - t0) f_s / (num_save - 1)`` an integer).

    **Raises:** `ValueError` for a `sample_rate` that is not a positive finite number, a
    negative or non-integer `delay_samples`, ``substeps < 1``, a `sensor` or `actuator` of
    the wrong type, a non-ideal sensor, actuator or delay without a `sample_rate`, or a
    `blend_time` that is not positive and finite; where the save times are known
    (`on_grid`, called by `simulate`, `monte_carlo`, `compare` and `tune`), a
    `delay_samples` as long as the horizon (no torque would ever reach the plant).
    """

    sample_rate: float | None = eqx.field(static=True, default=None)
    delay_samples: int = eqx.field(static=True, default=0, converter=_python_int)
    # Built per instance: a default made at class creation would start JAX's backend at
    # `import phadapt`, before the user (or `--devices`) could choose the device count.
    sensor: Sensor = eqx.field(default_factory=Sensor)
    actuator: Actuator = eqx.field(default_factory=Actuator)
    substeps: int = eqx.field(static=True, default=1, converter=_python_int)
    blend_time: Float[Array, ""] | None = None
    samples_per_save: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.sample_rate is not None and not (
            isinstance(self.sample_rate, int | float | np.integer | np.floating)
            and not isinstance(self.sample_rate, bool)
            and np.isfinite(self.sample_rate)
            and self.sample_rate > 0
        ):
            raise ValueError(
                f"`sample_rate` must be a positive number [Hz], got {self.sample_rate!r}."
            )
        if not (is_integer(self.delay_samples) and self.delay_samples >= 0):
            raise ValueError(
                f"`delay_samples` must be an int >= 0, got {self.delay_samples!r}."
            )
        if not (is_integer(self.substeps) and self.substeps >= 1):
            raise ValueError(f"`substeps` must be an int >= 1, got {self.substeps!r}.")
        if not isinstance(self.sensor, Sensor) or not isinstance(self.actuator, Actuator):
            raise ValueError("`sensor` must be a Sensor and `actuator` an Actuator.")
        if self.sample_rate is None and not (
            self.sensor.ideal and self.actuator.ideal and self.delay_samples == 0
        ):
            raise ValueError(
                "Sensors, actuators and delays act on a sampled controller: give `sample_rate`."
            )
        if self.blend_time is not None and is_concrete(self.blend_time):
            if not 0 < float(self.blend_time) < np.inf:
                raise ValueError(
                    f"`blend_time` must be positive and finite, got {self.blend_time}."
                )

    def check_joints(self, dof: int) -> None:
        """Refuse per-joint values (the sensor's `q_noise`, the actuator's `torque_limit`,
        the disturbance's `amplitude`) that are neither scalars nor one per joint of a
        system with `dof` joints.

        **Arguments:**

        - `dof`: the system's joints.

        **Returns:** `None`.

        **Raises:** `ValueError` naming the value that does not fit.
        """
        check_per_joint("Sensor.q_noise", self.sensor.q_noise, dof)
        check_per_joint("Actuator.torque_limit", self.actuator.torque_limit, dof)
        disturbance = self.actuator.disturbance
        if disturbance is not None:
            check_per_joint("Disturbance.amplitude", disturbance.amplitude, dof)

    @property
    def sampled(self) -> bool:
        return self.sample_rate is not None

    def on_grid(self, ts) -> "Deployment":
        """This deployment with the number of samples between the save times `ts`
        (concrete, equally spaced); the deployment itself when it is continuous.

        **Arguments:**

        - `ts`: the save times [s], concrete and equally spaced.

        **Returns:** a `Deployment` with `samples_per_save` set.

        **Raises:** `ValueError` if the save times are not a whole number (>= 1) of
        samples apart, or if `delay_samples` is not shorter than the horizon.
        """
        if not self.sampled:
            return self
        ts = np.asarray(ts, float)
        gaps = np.diff(ts) * self.sample_rate
        per = int(round(float(gaps[0])))
        if per < 1 or not np.allclose(gaps, per, rtol=0, atol=1e-6 * max(per, 1)):
            raise ValueError(
                f"The save times must be a whole number of samples apart at "
                f"{self.sample_rate} Hz (got {gaps[0]:.6g} samples): choose num_save so that "
                "(t1 - t0) * sample_rate / (num_save - 1) is an integer."
            )
        num_samples = per * (ts.shape[0] - 1)
        if self.delay_samples >= num_samples:
            # u_k acts from sample k + K on: no torque would reach the plant at all.
            raise ValueError(
                f"`delay_samples` ({self.delay_samples}) must be shorter than the horizon's "
                f"{num_samples} samples at {self.sample_rate} Hz: no torque would ever be "
                "applied."
            )
        return dataclasses.replace(self, samples_per_save=per)


def check_sample_memory(deployment, t1: float, num_save: int, dof: int, members: int) -> None:
    """Refuse, before anything is computed or written, a sampled batch of `members`
    solved at once whose save intervals hold more samples than memory.

    The loop over one save interval's samples keeps about ``8 (4 dof + 4)`` bytes per
    member and sample (the 2R arm's needs 64 without noise; the noise draws add
    ``16 dof``), so a high `sample_rate` with few save times runs out of memory late.

    **Arguments:**

    - `deployment`: the `Deployment` (or `None`: nothing to check); `t1`: the horizon
      [s] from 0; `num_save`: the save times; `dof`: the system's joints; `members`: the
      members solved at once (a chunk).

    **Returns:** `None`.

    **Raises:** `ValueError` with the estimate.
    """
    if deployment is None or not deployment.sampled or not int(num_save) >= 2:
        return  # nothing sampled, or a grid the solve itself refuses
    per_interval = float(t1) * deployment.sample_rate / (int(num_save) - 1)
    refuse_beyond_memory(
        int(members) * per_interval * 8 * (4 * dof + 4),
        f"{per_interval:.3g} samples per save interval ({deployment.sample_rate:g} Hz, "
        f"{num_save} save times over {float(t1):g} s) for {members} members at once",
        "save more often (--num-save), or lower the sample rate or the chunk",
    )


def initialized(controller: AbstractController, system: MechanicalSystem, x0, blend_time):
    """`controller` tracking the `BlendedTrajectory` from the state in `x0` (trajectory
    initialization); `system` is the plant (its real q' at t = 0 is the measured one)."""
    if blend_time is None:
        return controller
    q0, p0 = x0[: system.dof], x0[system.dof : 2 * system.dof]
    qdot0 = system.velocity(q0, p0, system.real)
    blended = BlendedTrajectory(controller.trajectory, q0, qdot0, blend_time)
    return eqx.tree_at(lambda c: c.trajectory, controller, blended)


class _Memory(eqx.Module):
    """What the controller's computer and the actuator carry between samples."""

    q_prev: Array
    v_prev: Array
    queue: Array  # (delay, k): torques computed but not yet applied
    u_applied: Array
    disturbance: Array
    saturated: Array  # per joint, samples at the limit so far
    first: Array


def _plant_rates(t, y, u_d, system, controller, layout):
    """``(q', p', integrands)`` of the plant under the held torque ``u_d = (u, d)``."""
    k = system.dof
    q, p = y[:k], y[k : 2 * k]
    u, dist = u_d
    theta = system.real
    qdot = system.velocity(q, p, theta)
    pdot = system.momentum_rate(q, qdot, u + dist(t), theta)
    qd, qd1, _ = controller.trajectory.derivatives(t)
    qbar, ybar = q - qd, qdot - qd1
    return jnp.concatenate([qdot, pdot, jnp.stack([qbar @ qbar, ybar @ ybar, u @ u])])


def _rk4(t, y, h, n, u_d, system, controller, layout):
    dt = h / n
    for i in range(n):
        s = t + i * dt

        def f(tt, yy):
            return _plant_rates(tt, yy, u_d, system, controller, layout)

        k1 = f(s, y)
        k2 = f(s + dt / 2, y + dt / 2 * k1)
        k3 = f(s + dt / 2, y + dt / 2 * k2)
        k4 = f(s + dt, y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def _sample(system, controller, deployment, t, x, memory: _Memory, draws):
    """One sample period ``[t, t + h)``: measure, control, hold, integrate the plant."""
    layout = _layout(system, controller)
    sensor, actuator = deployment.sensor, deployment.actuator
    h = 1.0 / deployment.sample_rate
    k = system.dof
    q, p, zhat, integrals = layout.split(x)
    qdot = system.velocity(q, p, system.real)
    # draws None: no noise is read (`_reads_noise`), the measured q is the true one (rounded)
    q_meas = sensor.measure(q, None if draws is None else draws[0])
    v, v_state = sensor.estimate_velocity(
        q_meas, memory.q_prev, memory.v_prev, qdot, h, memory.first
    )
    full = _zhat_or_zeros(system, zhat)
    u_now, zhat_dot = controller.control(system, t, q_meas, v, full)
    new_zhat = controller.project(system, full + h * zhat_dot)[: layout.num_adaptive]
    if deployment.delay_samples:
        command = memory.queue[0]
        queue = jnp.concatenate([memory.queue[1:], u_now[None]])
    else:
        command, queue = u_now, memory.queue
    u, hit = actuator.saturate(command)
    disturbance = actuator.disturbance
    dist_state = memory.disturbance
    if disturbance is None:

        def dist(_):
            return jnp.zeros_like(u)
    else:
        dist_state = disturbance.next_state(dist_state, None if draws is None else draws[1], h)

        def dist(tt):
            return disturbance.torque(tt, memory.disturbance)

    y = jnp.concatenate([q, p, integrals])
    y = _rk4(t, y, h, deployment.substeps, (u, dist), system, controller, layout)
    x_new = layout.join(y[:k], y[k : 2 * k], new_zhat, y[2 * k :])
    memory = _Memory(
        q_prev=q_meas,
        v_prev=v_state,
        queue=queue,
        u_applied=u,
        disturbance=dist_state,
        saturated=memory.saturated + hit,
        first=jnp.zeros_like(memory.first),
    )
    return x_new, memory


_lane_sample = lane_batched(_sample)


def _observe_held(t, x, memory: _Memory, system, controller, deployment) -> Observation:
    """The `Observation` of a saved state under the torque held just before it: the
    rate of H is taken along the sampled flow (held torque plus disturbance, estimates
    constant between samples), so ``lyapunov_rate + dissipation`` is the power the
    certificate (38) does not account for (input mismatch, disturbance)."""
    layout = _layout(system, controller)
    q, p, zhat, _ = layout.split(x)
    qdot = system.velocity(q, p, system.real)
    disturbance = deployment.actuator.disturbance
    dist = 0.0 if disturbance is None else disturbance.torque(t, memory.disturbance)
    pdot = system.momentum_rate(q, qdot, memory.u_applied + dist, system.real)
    xdot = layout.join(qdot, pdot, jnp.zeros_like(zhat), jnp.zeros(3, x.dtype))
    value, rate = lyapunov_and_rate(t, x, xdot, system, controller)
    qd, qd1, _ = controller.trajectory.derivatives(t)
    total = system.damping_matrix(q, qdot, system.real) + controller.gains.kd
    return Observation(
        qbar=q - qd,
        ybar=qdot - qd1,
        u=memory.u_applied,
        estimates=controller.estimates(system, _zhat_or_zeros(system, zhat)),
        lyapunov=value,
        lyapunov_rate=rate,
        dissipation=controller.dissipation(system, t, q, qdot),
        lambda_min=smallest_eigenvalue(0.5 * (total + total.T)),
    )


def _reads_noise(deployment: Deployment):
    """Whether a save interval reads its standard normal draws: True (a ``"noise"``
    disturbance), False (`q_noise` concretely zero), or, for a traced `q_noise`, the
    traced predicate ``q_noise != 0``, on which `solve_sampled` branches per interval (a
    real branch under vmap while `q_noise` is shared; a batched one evaluates both).

    The draws cost more than the rest of a sample, so they are skipped where nothing
    reads them; skipping changes no value (``q + 0 * w = q``). Draw ``[i, 0]`` is the
    sensor noise of sample ``i`` (read as ``q_noise * draw``), ``[i, 1]`` the noise
    disturbance's.
    """
    disturbance = deployment.actuator.disturbance
    if disturbance is not None and disturbance.kind == "noise":
        return True
    q_noise = deployment.sensor.q_noise
    if is_concrete(q_noise):
        return bool(np.any(np.asarray(q_noise)))
    return jnp.any(q_noise != 0)


def solve_sampled(system, controller, x0, ts, *, deployment: Deployment, key, lanes=False):
    """The sampled-data closed loop (module docstring) from `x0`, saved at `ts`.

    `deployment` must be `Deployment.on_grid` of `ts` (the samples per save interval are
    static); `key` (a ``jax.random.key``) drives the sensor noise and the noise
    disturbance: draw ``j`` of save interval ``j`` comes from ``fold_in(key, j)``, so
    the same key gives the same numbers at any batch size. ``lanes=True``: each sample
    on batch-last lanes under vmap (for batches). Pure and traceable (vmap, grad).
    """
    if deployment.samples_per_save is None:
        raise ValueError("Pass `deployment.on_grid(ts)`: the samples per save are static.")
    per, k = deployment.samples_per_save, system.dof
    h = 1.0 / deployment.sample_rate
    dtype = x0.dtype
    sample = _lane_sample if lanes else _sample
    memory = _Memory(
        q_prev=x0[:k],
        v_prev=jnp.zeros(k, dtype),
        queue=jnp.zeros((max(deployment.delay_samples, 1), k), dtype),
        u_applied=jnp.zeros(k, dtype),
        disturbance=jnp.zeros(k, dtype),
        saturated=jnp.zeros(k, dtype),
        first=jnp.ones((), dtype),
    )

    def samples(carry, j, draws):
        def step(carry_, i):
            x, mem = carry_
            t = ts[0] + (j * per + i).astype(dtype) * h
            d = None if draws is None else draws[i]
            return sample(system, controller, deployment, t, x, mem, d), None

        # Not unrolled: unrolling samples only grows the program (benchmarks/README.md,
        # "The 1 kHz sampled-data row": 5 unrolled took 1.2x the time, twice the compile).
        return jax.lax.scan(step, carry, jnp.arange(per))[0]

    reads_noise = _reads_noise(deployment)

    def interval(carry, j):
        def drawn(c):
            draws = jax.random.normal(jax.random.fold_in(key, j), (per, 2, k), dtype)
            return samples(c, j, draws)

        def noise_free(c):
            return samples(c, j, None)

        if isinstance(reads_noise, bool):
            carry = (drawn if reads_noise else noise_free)(carry)
        else:
            carry = jax.lax.cond(reads_noise, drawn, noise_free, carry)
        return carry, carry

    _, (xs, memories) = jax.lax.scan(interval, (x0, memory), jnp.arange(ts.shape[0] - 1))
    xs = jnp.concatenate([x0[None], xs])
    memories = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), memory, memories)
    obs = jax.vmap(lambda t, x, m: _observe_held(t, x, m, system, controller, deployment))(
        ts, xs, memories
    )
    num_samples = (ts.shape[0] - 1) * per
    sol = solution_from_states(
        system,
        controller,
        ts,
        xs,
        diffrax.RESULTS.successful,
        num_samples * deployment.substeps,
        obs,
        saturation_fraction=memories.saturated[-1] / num_samples,
        balance="none",
    )
    # Fixed steps never fail on their own: a loop that runs away stays "successful"
    # until it overflows, so its growth is flagged here (`DIVERGENCE_BOUND`).
    motion = slice(0, 2 * k + _layout(system, controller).num_adaptive)
    scale = 1.0 + jnp.max(jnp.abs(x0[motion]))
    diverged = jnp.any(jnp.abs(xs[:, motion]) > DIVERGENCE_BOUND * scale)
    status = jnp.where(
        (sol.status == Status.SUCCESS) & diverged, Status.DIVERGED, sol.status
    ).astype(sol.status.dtype)
    return eqx.tree_at(lambda s: s.status, sol, status)
