"""What stands between the controller and the plant on a real machine: the sensor (encoder
quantisation, noise on q, the velocity estimate) and the actuator (torque limits, an
external disturbance torque). Used by the sampled-data loop (`phadapt._sim._sampled`).

All amplitudes are array fields (new values do not recompile); kinds are static.
"""

import math

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, Float, Vector
from .._misc import is_concrete

#: Velocity estimates the controller can use.
VELOCITIES = ("exact", "difference", "filtered")
#: Disturbance torques.
DISTURBANCES = ("constant", "sine", "noise")


def _check_non_negative(name, value):
    if is_concrete(value) and not bool(jnp.all(jnp.isfinite(value) & (value >= 0))):
        raise ValueError(f"`{name}` must be finite and >= 0, got {value}.")


class Sensor(eqx.Module):
    """Joint encoders and the velocity the controller uses.

    - `q_noise`: standard deviation of additive Gaussian noise on each measured q [rad].
    - `encoder_counts`: counts per revolution (``None``: no quantisation); the measured q
      is rounded to the nearest multiple of ``2 pi / counts`` (after the noise).
    - `velocity`: ``"exact"`` (the plant's q', a "perfect" tachometer), ``"difference"``
      (backward difference ``(q_k - q_{k-1}) / h`` of the measured q, zero at the first
      sample) or ``"filtered"`` (that difference through a first-order low-pass of time
      constant `tau`, discretised by backward Euler: ``v_k = v_{k-1} + h / (tau + h)
      (dq_k - v_{k-1})``).
    """

    q_noise: Float[Array, ""]
    tau: Float[Array, ""]
    encoder_counts: int | None = eqx.field(static=True)
    velocity: str = eqx.field(static=True)

    def __init__(self, q_noise=0.0, encoder_counts=None, velocity="exact", tau=0.0):
        self.q_noise = jnp.asarray(q_noise, float)
        self.tau = jnp.asarray(tau, float)
        self.encoder_counts = None if encoder_counts is None else int(encoder_counts)
        self.velocity = velocity

    def __check_init__(self):
        if self.velocity not in VELOCITIES:
            raise ValueError(f"`velocity` must be one of {VELOCITIES}, got {self.velocity!r}.")
        if self.encoder_counts is not None and self.encoder_counts < 1:
            raise ValueError(f"`encoder_counts` must be >= 1, got {self.encoder_counts}.")
        _check_non_negative("q_noise", self.q_noise)
        _check_non_negative("tau", self.tau)
        if self.velocity == "filtered" and is_concrete(self.tau) and not float(self.tau) > 0:
            raise ValueError("A filtered velocity needs a time constant `tau` > 0.")

    @property
    def ideal(self) -> bool:
        exact = self.velocity == "exact" and self.encoder_counts is None
        return exact and is_concrete(self.q_noise) and float(self.q_noise) == 0

    def measure(self, q: Vector, noise: Vector) -> Vector:
        """The measured q from the true one and a standard normal draw `noise`."""
        q = q + self.q_noise * noise
        if self.encoder_counts is None:
            return q
        step = 2 * math.pi / self.encoder_counts
        return jnp.round(q / step) * step

    def estimate_velocity(self, q_meas, q_prev, v_prev, qdot, h, first):
        """``(v_k, filter state)`` from this and the previous measurement."""
        if self.velocity == "exact":
            return qdot, v_prev
        diff = jnp.where(first, 0.0, (q_meas - q_prev) / h)
        if self.velocity == "difference":
            return diff, diff
        v = v_prev + h / (self.tau + h) * (diff - v_prev)
        return v, v


class Disturbance(eqx.Module):
    """A bounded external torque added to the plant's input, per joint.

    - ``"constant"``: ``d = amplitude``;
    - ``"sine"``: ``d = amplitude sin(2 pi frequency t)``;
    - ``"noise"``: band-limited noise: unit Gaussian draws per sample through the
      first-order filter ``d_{k+1} = a d_k + sqrt(1 - a^2) amplitude w_k``,
      ``a = exp(-2 pi frequency h)`` (stationary standard deviation `amplitude`, cutoff
      `frequency` [Hz]), clipped to ``+-3 amplitude`` so that it is bounded; held
      between samples.
    """

    amplitude: Vector
    frequency: Float[Array, ""]
    kind: str = eqx.field(static=True)

    def __init__(self, kind, amplitude, frequency=0.0):
        self.kind = kind
        self.amplitude = jnp.asarray(amplitude, float)
        self.frequency = jnp.asarray(frequency, float)

    def __check_init__(self):
        if self.kind not in DISTURBANCES:
            raise ValueError(f"`kind` must be one of {DISTURBANCES}, got {self.kind!r}.")
        if self.amplitude.ndim > 1:
            raise ValueError("`amplitude` must be a scalar or one value per joint.")
        if self.kind != "constant":
            _check_non_negative("frequency", self.frequency)

    def next_state(self, state: Vector, draw: Vector, h) -> Vector:
        """The held noise value of the next sample (unused for the other kinds)."""
        if self.kind != "noise":
            return state
        a = jnp.exp(-2 * math.pi * self.frequency * h)
        bound = 3 * jnp.abs(self.amplitude)
        new = a * state + jnp.sqrt(1 - a**2) * self.amplitude * draw
        return jnp.clip(new, -bound, bound)

    def torque(self, t, state: Vector) -> Vector:
        if self.kind == "constant":
            return self.amplitude + jnp.zeros_like(state)
        if self.kind == "sine":
            return self.amplitude * jnp.sin(2 * math.pi * self.frequency * t) + 0 * state
        return state


class Actuator(eqx.Module):
    """Per-joint torque limits (``|u_i| <= torque_limit_i``, ``None``: unlimited) and an
    optional external `Disturbance` torque."""

    torque_limit: Vector | None = None
    disturbance: Disturbance | None = None

    def __check_init__(self):
        if self.torque_limit is not None:
            limit = jnp.asarray(self.torque_limit)
            if is_concrete(limit) and not bool(jnp.all(limit > 0)):
                raise ValueError(f"`torque_limit` must be positive, got {limit}.")

    @property
    def ideal(self) -> bool:
        return self.torque_limit is None and self.disturbance is None

    def saturate(self, u: Vector) -> tuple[Vector, Vector]:
        """The applied torque and, per joint, whether the command hit its limit."""
        if self.torque_limit is None:
            return u, jnp.zeros_like(u)
        limit = jnp.broadcast_to(jnp.asarray(self.torque_limit, u.dtype), u.shape)
        return jnp.clip(u, -limit, limit), (jnp.abs(u) > limit).astype(u.dtype)
