"""Desired trajectories q_d(t); q_d' and q_d'' come from forward-mode autodiff."""

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._custom_types import Array, Float, ScalarLike, Vector


class AbstractTrajectory(eqx.Module):
    """A desired motion ``t -> q_d(t)``; ``derivatives(t)`` gives ``(q_d, q_d', q_d'')`` by
    nested ``jax.jvp``. Subclasses implement ``__call__(t)``.
    """

    @abc.abstractmethod
    def __call__(self, t: ScalarLike) -> Vector:
        """The desired position ``q_d(t)``."""

    def derivatives(self, t: ScalarLike) -> tuple[Vector, Vector, Vector]:
        """``(q_d, q_d', q_d'')`` at time ``t``."""
        t = jnp.asarray(t, jnp.result_type(float))
        one = jnp.ones_like(t)

        def position_and_velocity(t_):
            return jax.jvp(self.__call__, (t_,), (one,))

        (qd, qd1), (_, qd2) = jax.jvp(position_and_velocity, (t,), (one,))
        return qd, qd1, qd2


class Sinusoid(AbstractTrajectory):
    """``q_id(t) = offset_i + c_i sin(omega_i t + phase_i)``, eq. (42)-(43) of the paper.

    **Arguments:**

    - `amplitude`: ``c``, one value per joint (the paper: ``(1, 1)``).
    - `frequency`: ``omega`` in rad/s (default one).
    - `phase`, `offset`: default zero (extensions of the paper's motion).

    **Raises:** `ValueError` if `amplitude` is not one value per joint, if `frequency`,
    `phase` or `offset` is neither a scalar nor one value per joint, or if a concrete value
    is not finite.
    """

    amplitude: Vector
    frequency: Vector
    phase: Vector
    offset: Vector

    def __init__(self, amplitude=(1.0, 1.0), frequency=None, phase=None, offset=None):
        dtype = jnp.result_type(float)
        # NumPy where concrete: no program compiled for the broadcasts
        concrete = is_concrete(amplitude, frequency, phase, offset)
        xp = np if concrete else jnp
        try:
            amplitude = xp.asarray(amplitude, dtype)
            frequency, phase, offset = (
                None if v is None else xp.asarray(v, dtype) for v in (frequency, phase, offset)
            )
        except (TypeError, ValueError):
            raise ValueError(
                "`amplitude`, `frequency`, `phase` and `offset` must be numbers, got "
                f"{amplitude!r}, {frequency!r}, {phase!r}, {offset!r}."
            ) from None
        for name, value in (("frequency", frequency), ("phase", phase), ("offset", offset)):
            if value is not None and not _broadcasts_to(np.shape(value), amplitude.shape):
                raise ValueError(
                    f"`{name}` must be a scalar or one value per joint like `amplitude` "
                    f"{amplitude.shape}, got shape {np.shape(value)}."
                )
        zeros = xp.zeros_like(amplitude)
        frequency = zeros + (1.0 if frequency is None else xp.asarray(frequency, dtype))
        phase = zeros if phase is None else xp.asarray(phase, dtype) + zeros
        offset = zeros if offset is None else xp.asarray(offset, dtype) + zeros
        self.amplitude, self.frequency, self.phase, self.offset = (
            jnp.asarray(x) for x in (amplitude, frequency, phase, offset)
        )
        if self.amplitude.ndim != 1:
            raise ValueError(
                f"`amplitude` must be one value per joint, got shape {self.amplitude.shape}."
            )
        if concrete:
            for name in ("amplitude", "frequency", "phase", "offset"):
                value = np.asarray(getattr(self, name))
                if not np.all(np.isfinite(value)):
                    raise ValueError(f"`{name}` must be finite, got {value}.")

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(self.frequency * t + self.phase)


def _broadcasts_to(shape, target) -> bool:
    try:
        return np.broadcast_shapes(shape, target) == target
    except ValueError:
        return False


class FunctionTrajectory(AbstractTrajectory):
    """Wraps any JAX function ``t -> q_d(t)`` as an `AbstractTrajectory`.

    **Arguments:**

    - `fn`: a twice-differentiable JAX function of the time returning shape ``(k,)``.
    """

    fn: Callable = eqx.field(static=True)

    def __call__(self, t):
        return jnp.asarray(self.fn(t))


def as_trajectory(trajectory) -> AbstractTrajectory:
    if isinstance(trajectory, AbstractTrajectory):
        return trajectory
    if callable(trajectory):
        return FunctionTrajectory(trajectory)
    raise ValueError(
        "A desired trajectory must be an AbstractTrajectory or a function t -> q_d(t), "
        f"got {type(trajectory).__name__}."
    )


def quintic_blend(s):
    """``phi(s) = 1 - 10 s^3 + 15 s^4 - 6 s^5`` on ``[0, 1]``, 0 after: phi(0) = 1, and
    phi, phi', phi'' vanish at s = 1 (so the blend is C^2), phi'(0) = phi''(0) = 0."""
    s = jnp.clip(s, 0.0, 1.0)
    return 1.0 - s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


class BlendedTrajectory(AbstractTrajectory):
    """Trajectory initialization (paper Sec. V, after Krstic, Kanellakopoulos and
    Kokotovic 1995; METHOD.md)::

        q_r(t) = q_d(t) + phi(t / T) (e0 + t e1),   e0 = q(0) - q_d(0), e1 = q'(0) - q_d'(0)

    with the quintic `quintic_blend` ``phi``: ``q_r(0) = q(0)``, ``q_r'(0) = q'(0)``, C^2,
    and ``q_r = q_d`` from ``t = T`` on. A law tracking it starts with qbar(0) = ybar(0) = 0:
    the law (30), (33) starts without a tracking error and H(0) (36) holds only the
    parameter error; a short `blend_time` costs torque, since q_r must reach q_d fast
    (`phadapt.paper.initialization_study` quantifies both). The blend is anchored at
    ``t = 0``. Fields are arrays: a new initial state or blend time does not recompile.
    ``Deployment(blend_time=T)`` builds one per member from its own initial state.

    **Arguments:**

    - `desired`: the desired motion ``q_d``, an `AbstractTrajectory` or a function
      ``t -> q_d(t)``.
    - `q0`: the initial position ``q(0)`` [rad], one value per joint.
    - `qdot0`: the initial velocity ``q'(0)`` [rad/s], one value per joint.
    - `blend_time`: ``T`` [s], the time after which ``q_r = q_d``.

    **Raises:** `ValueError` if `q0` or `qdot0` does not have the trajectory's shape or
    (when concrete) is not finite, or if a concrete `blend_time` is not positive and
    finite.
    """

    desired: AbstractTrajectory
    e0: Vector
    e1: Vector
    blend_time: Float[Array, ""]

    def __init__(self, desired, q0, qdot0, blend_time):
        self.desired = as_trajectory(desired)
        dtype = jnp.result_type(float)
        qd, qd1, _ = self.desired.derivatives(0.0)
        self.e0 = jnp.asarray(q0, dtype) - qd
        self.e1 = jnp.asarray(qdot0, dtype) - qd1
        self.blend_time = jnp.asarray(blend_time, dtype)
        if self.e0.shape != qd.shape or self.e1.shape != qd.shape:
            raise ValueError(
                f"`q0` and `qdot0` must have the trajectory's shape {qd.shape}, got "
                f"{self.e0.shape} and {self.e1.shape}."
            )
        if is_concrete(self.blend_time) and not 0 < float(self.blend_time) < np.inf:
            raise ValueError(
                f"`blend_time` must be positive and finite, got {float(self.blend_time)}."
            )
        for name, value, error in (("q0", q0, self.e0), ("qdot0", qdot0, self.e1)):
            if is_concrete(error) and not np.all(np.isfinite(np.asarray(error))):
                raise ValueError(f"`{name}` must be finite, got {np.asarray(value)}.")

    def __call__(self, t):
        return self.desired(t) + quintic_blend(t / self.blend_time) * (self.e0 + t * self.e1)
