"""What stands between the controller and the plant on a real machine: the sensor (encoder
quantisation, noise on q, the velocity estimate) and the actuator (torque limits, an
external disturbance torque). Used by the sampled-data loop (`phadapt._sim._sampled`).

All amplitudes are array fields (new values do not recompile); kinds are static.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_concrete
from .._custom_types import Array, Float, Vector

#: Velocity estimates the controller can use.
VELOCITIES = ("exact", "difference", "filtered")
#: Disturbance torques.
DISTURBANCES = ("constant", "sine", "noise")


def _check_non_negative(name, value):
    if is_concrete(value):
        checked = np.asarray(value)  # on the host: no program compiled for a check
        if not np.all(np.isfinite(checked) & (checked >= 0)):
            raise ValueError(f"`{name}` must be finite and >= 0, got {value}.")


def _as_float(name, value):
    """`value` as a float array, or `ValueError` naming the argument (e.g. a string)."""
    message = f"`{name}` must be a number or one per joint, got {value!r}."
    return as_numbers(value, message=message, xp=jnp)


def check_per_joint(name: str, value, dof: int) -> None:
    """Refuse a per-joint amplitude that is neither a scalar (or one value, ``(1,)``, which
    broadcasts as the command line's ``--torque-limit 6`` does) nor one value per joint."""
    if value is not None and np.shape(value) not in ((), (1,), (dof,)):
        raise ValueError(
            f"`{name}` must be a scalar or one value per joint ({dof},), got shape "
            f"{np.shape(value)}."
        )


class Sensor(eqx.Module):
    """Joint encoders and the velocity the controller uses, for a sampled `Deployment`.

    At each sample the measured q is the true one plus Gaussian noise, then rounded to the
    encoder resolution; the controller's velocity is the plant's q', a backward difference
    of the measured q, or that difference low-pass filtered. The amplitudes `q_noise` and
    `tau` are array fields (new values do not recompile); `encoder_counts` and `velocity`
    are static. ``Sensor()`` is the ideal sensor (exact q and q').

    **Arguments:**

    - `q_noise`: standard deviation of additive Gaussian noise on each measured q [rad],
      a scalar or one value per joint (default 0). The draws come from the simulation's
      `key`, a stream of their own per member, so the same key gives the same noise at any
      batch size.
    - `encoder_counts`: counts per revolution (default ``None``: no quantisation); the
      measured q is rounded to the nearest multiple of ``2 pi / encoder_counts`` [rad]
      (after the noise).
    - `velocity`: the velocity estimate ``v_k`` the controller uses (default ``"exact"``):
        - ``"exact"``: the plant's q' (a perfect tachometer; noise and quantisation then
          act on q only);
        - ``"difference"``: the backward difference ``(q_k - q_{k-1}) / h`` of the
          measured q (zero at the first sample);
        - ``"filtered"``: that difference through a first-order low-pass of time constant
          `tau`, discretised by backward Euler:
          ``v_k = v_{k-1} + h / (tau + h) (dq_k - v_{k-1})``.
    - `tau`: the filter's time constant [s] (default 0; must be > 0 for ``"filtered"``,
      unused otherwise).

    **Raises:** `ValueError` for an unknown `velocity`, `encoder_counts` not an integer
    >= 1, a negative or non-finite `q_noise` or `tau`, a `q_noise` that is neither a
    scalar nor a vector, or a ``"filtered"`` velocity without ``tau > 0``.
    """

    q_noise: Float[Array, ""]
    tau: Float[Array, ""]
    encoder_counts: int | None = eqx.field(static=True)
    velocity: str = eqx.field(static=True)

    def __init__(self, q_noise=0.0, encoder_counts=None, velocity="exact", tau=0.0):
        self.q_noise = _as_float("q_noise", q_noise)
        self.tau = _as_float("tau", tau)
        if encoder_counts is not None and not (
            np.ndim(encoder_counts) == 0
            and np.issubdtype(np.asarray(encoder_counts).dtype, np.integer)
        ):
            raise ValueError(f"`encoder_counts` must be an integer, got {encoder_counts!r}.")
        self.encoder_counts = None if encoder_counts is None else int(encoder_counts)
        self.velocity = velocity

    def __check_init__(self):
        if self.velocity not in VELOCITIES:
            raise ValueError(f"`velocity` must be one of {VELOCITIES}, got {self.velocity!r}.")
        if self.q_noise.ndim > 1:
            raise ValueError(
                f"`q_noise` must be a scalar or one value per joint, got shape "
                f"{self.q_noise.shape}."
            )
        if self.encoder_counts is not None and self.encoder_counts < 1:
            raise ValueError(f"`encoder_counts` must be >= 1, got {self.encoder_counts}.")
        _check_non_negative("q_noise", self.q_noise)
        _check_non_negative("tau", self.tau)
        if self.velocity == "filtered" and is_concrete(self.tau) and not float(self.tau) > 0:
            raise ValueError("A filtered velocity needs a time constant `tau` > 0.")

    @property
    def ideal(self) -> bool:
        exact = self.velocity == "exact" and self.encoder_counts is None
        return exact and is_concrete(self.q_noise) and not np.any(np.asarray(self.q_noise))

    def measure(self, q: Vector, noise: Vector | None) -> Vector:
        """The measured q from the true one and a standard normal draw `noise` (None: no
        noise, ``q_noise`` is zero)."""
        if noise is not None:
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
    """A bounded external torque ``d(t)`` added to the plant's input, per joint (the
    plant sees ``u + d``, after the `Actuator`'s torque limit): held by an `Actuator` of a
    sampled `Deployment`. The controller does not know it, so the balance (38) is not
    claimed (`ClosedLoopSolution.energy_residual` is then the power it does not account
    for). `amplitude` and `frequency` are array fields; `kind` is static.

    **Arguments:**

    - `kind`: the form of ``d``:
        - ``"constant"``: ``d = amplitude``;
        - ``"sine"``: ``d = amplitude sin(2 pi frequency t)``;
        - ``"noise"``: band-limited noise: unit Gaussian draws ``w_k`` per sample through
          the first-order filter ``d_{k+1} = a d_k + sqrt(1 - a^2) amplitude w_k``,
          ``a = exp(-2 pi frequency h)`` (stationary standard deviation `amplitude`,
          cutoff `frequency`), starting from ``d_0 = 0``, clipped to ``+-3 amplitude`` so
          that it is bounded, and held between samples. Its draws come from the
          simulation's `key`.
    - `amplitude`: [N m] (or the joint's force unit), a scalar or one value per joint:
      the constant value, the sine's amplitude or the noise's standard deviation.
    - `frequency`: [Hz] the sine's frequency or the noise's cutoff (default 0; unused for
      ``"constant"``).

    **Raises:** `ValueError` for an unknown `kind`, an `amplitude` that is neither a
    scalar nor a vector or is not finite, or a negative or non-finite `frequency`
    (``"sine"``, ``"noise"``).
    """

    amplitude: Vector
    frequency: Float[Array, ""]
    kind: str = eqx.field(static=True)

    def __init__(self, kind, amplitude, frequency=0.0):
        self.kind = kind
        self.amplitude = _as_float("amplitude", amplitude)
        self.frequency = _as_float("frequency", frequency)

    def __check_init__(self):
        if self.kind not in DISTURBANCES:
            raise ValueError(f"`kind` must be one of {DISTURBANCES}, got {self.kind!r}.")
        if self.amplitude.ndim > 1:
            raise ValueError("`amplitude` must be a scalar or one value per joint.")
        if is_concrete(self.amplitude) and not np.all(np.isfinite(np.asarray(self.amplitude))):
            raise ValueError(f"`amplitude` must be finite, got {self.amplitude}.")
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
    """The joints' actuators in a sampled `Deployment`: torque limits and an external
    disturbance. ``Actuator()`` is the ideal one (unlimited, no disturbance).

    The held command ``u_k`` is clipped to ``|u_i| <= torque_limit_i`` before it reaches
    the plant; the fraction of samples at which joint ``i``'s command hit its limit is the
    solution's ``saturation_fraction``. The `disturbance` is added after the limit.

    **Fields:**

    - `torque_limit`: the per-joint limits [N m] (or the joint's force unit), a positive
      scalar or one value per joint (default ``None``: unlimited).
    - `disturbance`: a `Disturbance` torque added to the plant's input (default ``None``:
      none).

    **Raises:** `ValueError` if a concrete `torque_limit` is not positive, if
    `torque_limit` is neither a scalar nor a vector of numbers, or if `disturbance` is
    not a `Disturbance`.
    """

    torque_limit: Vector | None = None
    disturbance: Disturbance | None = None

    def __check_init__(self):
        if self.torque_limit is not None:
            limit = self.torque_limit
            if is_concrete(limit):
                message = f"`torque_limit` must be a number or one per joint, got {limit!r}."
                checked = as_numbers(limit, message=message)
                if checked.ndim > 1:
                    raise ValueError(
                        f"`torque_limit` must be a scalar or one value per joint, got shape "
                        f"{checked.shape}."
                    )
                if not np.all(checked > 0):
                    raise ValueError(f"`torque_limit` must be positive, got {limit}.")
        if self.disturbance is not None and not isinstance(self.disturbance, Disturbance):
            raise ValueError(
                f"`disturbance` must be a Disturbance, got {type(self.disturbance).__name__}."
            )

    @property
    def ideal(self) -> bool:
        return self.torque_limit is None and self.disturbance is None

    def saturate(self, u: Vector) -> tuple[Vector, Vector]:
        """The applied torque and, per joint, whether the command hit its limit."""
        if self.torque_limit is None:
            return u, jnp.zeros_like(u)
        limit = jnp.broadcast_to(jnp.asarray(self.torque_limit, u.dtype), u.shape)
        return jnp.clip(u, -limit, limit), (jnp.abs(u) > limit).astype(u.dtype)
