"""Who the members of a batch are: samplers of initial states and real parameters."""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete, is_integer
from .._controllers import AbstractController
from .._custom_types import Array, Float, Int, ParamVector, Vector
from .._robots import parameter_names
from .._robots._parameters import pack
from .._systems import MechanicalSystem


class Sample(eqx.Module):
    """The inputs of one member: initial state ``(q0, p0)`` and the plant's real parameters.

    **Fields:**

    - `q0`, `p0`: shape ``(k,)``.
    - `theta`: the member's real parameters, shape ``(m,)`` (``system.parameter_names``).
    """

    q0: Vector
    p0: Vector
    theta: ParamVector


Sampler = Callable[[Array, Int[Array, ""], MechanicalSystem, AbstractController], Sample]
"""The type of a sampler: ``sampler(key, index, system, controller) -> Sample``, a
traceable function that draws member ``index`` from its own ``key``
(``jax.random.fold_in(seed_key, index)``). `UniformSampler` and
`phadapt.paper.RadialSampler` are samplers; any function of this form is one.
"""


class UniformSampler(eqx.Module):
    """Independent uniform draws around a reference case, per member.

    - ``qbar(0)_i ~ U(-q0_spread, q0_spread)`` [rad], i.e. ``q0 = q_d(t0) + qbar(0)``.
    - ``velocity="p"``: ``p0_i ~ p0_center_i + U(-velocity_spread, velocity_spread)``
      (the paper starts from ``p0 = 0``); ``velocity="ybar"``: ``ybar(0)_i ~ U(-s, s)``
      and ``p0 = M_theta(q0) (q_d'(t0) + ybar(0))`` with the member's real parameters.
    - ``theta_j = c_j (1 + U(-param_spread, param_spread))`` with ``c`` the system's
      ``real`` values (``center="real"``, default: the paper's Table I) or its ``nominal``
      values (``center="nominal"``; a parameter whose nominal is 0 then stays 0).

    Spreads are array fields: changing them does not recompile.

    **Arguments:**

    - `q0_spread`: half-width of ``qbar(0)`` [rad] (0.5).
    - `param_spread`: relative half-width of the real parameters (0.2).
    - `velocity_spread`: half-width ``s`` of ``p0`` or ``ybar(0)`` (0).
    - `velocity`: ``"p"`` or ``"ybar"``: which of the two is drawn.
    - `center`: ``"real"`` or ``"nominal"``: the centre of the parameter draws.
    - `p0_center`: the centre of ``p0`` (zeros).

    **Raises:** `ValueError` for an unknown `velocity` or `center`, a spread that is not
    a finite number in its range, a `p0_center` that is not finite, or (when drawn) a
    `p0_center` that is not one value per joint.
    """

    q0_spread: Float[Array, ""]
    velocity_spread: Float[Array, ""]
    param_spread: Float[Array, ""]
    p0_center: Float[Array, " k"] | None
    velocity: str = eqx.field(static=True)
    center: str = eqx.field(static=True)

    def __init__(
        self,
        q0_spread=0.5,
        param_spread=0.2,
        velocity_spread=0.0,
        *,
        velocity: str = "p",
        center: str = "real",
        p0_center=None,
    ):
        for name, value in (
            ("q0_spread", q0_spread),
            ("velocity_spread", velocity_spread),
            ("param_spread", param_spread),
        ):
            if not _is_number(value):
                raise ValueError(f"`{name}` must be a number, got {value!r}.")
        for name, value in (("q0_spread", q0_spread), ("velocity_spread", velocity_spread)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"`{name}` must be finite and >= 0, got {value}.")
        if not (np.isfinite(param_spread) and 0 <= param_spread < 1):
            raise ValueError(
                f"`param_spread` is relative and must lie in [0, 1) so that parameters keep "
                f"their sign, got {param_spread}."
            )
        if velocity not in ("p", "ybar"):
            raise ValueError(f'`velocity` must be "p" or "ybar", got {velocity!r}.')
        if center not in ("real", "nominal"):
            raise ValueError(f'`center` must be "real" or "nominal", got {center!r}.')
        dtype = jnp.result_type(float)
        self.q0_spread = jnp.asarray(q0_spread, dtype)
        self.velocity_spread = jnp.asarray(velocity_spread, dtype)
        self.param_spread = jnp.asarray(param_spread, dtype)
        self.p0_center = None if p0_center is None else jnp.asarray(p0_center, dtype)
        if self.p0_center is not None and not np.all(np.isfinite(np.asarray(self.p0_center))):
            raise ValueError(f"`p0_center` must be finite, got {self.p0_center}.")
        self.velocity = velocity
        self.center = center

    def __call__(self, key, index, system, controller) -> Sample:
        del index
        k, m = system.dof, system.num_parameters
        if self.p0_center is not None and self.p0_center.shape not in ((), (1,), (k,)):
            raise ValueError(
                f"`p0_center` must be one value per joint ({k},), got shape "
                f"{self.p0_center.shape}."
            )
        kq, kv, kt = jax.random.split(key, 3)
        dtype = system.real.dtype
        centre = system.real if self.center == "real" else system.nominal
        unit = jax.random.uniform(kt, (m,), dtype, -1.0, 1.0)
        theta = centre * (1.0 + self.param_spread * unit)
        qd, qd1, _ = controller.trajectory.derivatives(0.0)
        q0 = qd + self.q0_spread * jax.random.uniform(kq, (k,), dtype, -1.0, 1.0)
        dv = self.velocity_spread * jax.random.uniform(kv, (k,), dtype, -1.0, 1.0)
        if self.velocity == "ybar":
            p0 = system.mass(q0, theta) @ (qd1 + dv)
        else:
            p0 = dv if self.p0_center is None else self.p0_center + dv
        return Sample(q0=q0, p0=p0, theta=theta)


def _is_number(value) -> bool:
    """A real scalar (Python, NumPy or a concrete JAX scalar), not a bool or a string."""
    return np.ndim(value) == 0 and (
        np.issubdtype(np.asarray(value).dtype, np.integer)
        or np.issubdtype(np.asarray(value).dtype, np.floating)
    )


class RadialSampler(eqx.Module):
    """The Sec. V sampler: member ``i`` starts at ``qbar(0) = radii[i // D] * direction_i``
    with ``D`` = `num_directions`, the real parameters of the system (no parameter spread).

    Directions are evenly spaced angles for two joints, random unit vectors otherwise.

    **Arguments:**

    - `radii`: the radii ``||qbar(0)||`` [rad].
    - `num_directions`: ``D``, the members per radius.
    - `velocity`: ``"p"`` (``p0 = 0``, the paper's start) or ``"ybar"`` (``ybar(0) = 0``:
      on the desired velocity, so only the position error differs from zero).

    It draws ``len(radii) * num_directions`` distinct members (`num_members`);
    `phadapt.monte_carlo` refuses a larger `n`.

    **Raises:** `ValueError` for `radii` that are not a 1-D array of finite non-negative
    values (when concrete), a `num_directions` that is not a positive integer, or an
    unknown `velocity`.
    """

    radii: Float[Array, " r"]
    num_directions: int = eqx.field(static=True)
    velocity: str = eqx.field(static=True)

    def __check_init__(self):
        if not (is_integer(self.num_directions) and self.num_directions >= 1):
            raise ValueError(
                f"`num_directions` must be a positive integer, got {self.num_directions!r}."
            )
        if self.velocity not in ("p", "ybar"):
            raise ValueError(f'`velocity` must be "p" or "ybar", got {self.velocity!r}.')
        if np.ndim(self.radii) != 1:
            raise ValueError(f"`radii` must be a 1-D array, got shape {np.shape(self.radii)}.")
        if is_concrete(self.radii):
            radii = np.asarray(self.radii, float)
            if not np.all(np.isfinite(radii) & (radii >= 0)):
                raise ValueError(f"`radii` must be finite and >= 0, got {radii}.")

    @property
    def num_members(self) -> int:
        """``len(radii) * num_directions``: the distinct members it draws."""
        return int(np.shape(self.radii)[0]) * self.num_directions

    def __call__(self, key, index, system, controller) -> Sample:
        radius = self.radii[index // self.num_directions]
        j = index % self.num_directions
        dtype = system.real.dtype
        if system.dof == 2:
            angle = 2 * jnp.pi * j.astype(dtype) / self.num_directions
            direction = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        else:
            direction = jax.random.normal(key, (system.dof,), dtype)
            direction = direction / jnp.linalg.norm(direction)
        qd, qd1, _ = controller.trajectory.derivatives(0.0)
        q0 = qd + radius * direction
        theta = system.real
        if self.velocity == "ybar":
            p0 = system.mass(q0, theta) @ qd1
        else:
            p0 = jnp.zeros(system.dof, dtype)
        return Sample(q0=q0, p0=p0, theta=theta)


def member_inputs(sampler, key, index, system, controller):
    """The member's sample; a non-finite one is replaced by the reference case (and
    flagged) so that it cannot stall the batch."""
    sample = sampler(jax.random.fold_in(key, index), index, system, controller)
    if not isinstance(sample, Sample):
        raise ValueError(
            f"The sampler must return a phadapt.Sample, got {type(sample).__name__}."
        )
    k, m = system.dof, system.num_parameters
    for name, size in (("q0", k), ("p0", k), ("theta", m)):
        shape = jnp.shape(getattr(sample, name))
        if shape != (size,):
            raise ValueError(
                f"The sampler returned `{name}` of shape {shape}; this system needs ({size},)."
            )
    sample = Sample(
        *(jnp.asarray(x, system.real.dtype) for x in (sample.q0, sample.p0, sample.theta))
    )
    finite = jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(sample)])
    )
    qd = controller.trajectory.derivatives(0.0)[0]
    safe = Sample(
        jnp.where(finite, sample.q0, qd),
        jnp.where(finite, sample.p0, 0.0),
        jnp.where(finite, sample.theta, system.real),
    )
    return sample, safe, finite


def _point_payload(mass, com):
    """The 10 parameters of a point mass at `com` (JAX, traceable)."""
    inertia = mass * (jnp.dot(com, com) * jnp.eye(3) - jnp.outer(com, com))
    return pack(mass, mass * com, inertia)


class PayloadSampler(eqx.Module):
    """A Monte Carlo sampler (as `Sampler`) of members carrying a random point-mass
    payload: mass ``U(mass_range)``, centre of mass uniform in the cube
    ``|c_i| <= com_offset`` of the payload frame, the payload's 10 parameters set
    accordingly and all other parameters at their real values; the initial error
    ``qbar(0)_i ~ U(-q0_spread, q0_spread)`` about ``q_d(0)``, and ``p0 = 0``.

    **Fields:**

    - `mass_range`: ``(low, high)`` of the payload mass (kg); default ``(0.0, 3.0)``.
    - `com_offset`: half-width of the centre-of-mass cube (m); default 0.1.
    - `q0_spread`: half-width of the initial position error (rad or m); default 0.05.
    - `payload`: the payload's name; its 10 parameters (``"<payload>.m"``, ...) must all
      be uncertain. Default ``"payload"``.

    **Raises:** `ValueError`, when called, if some of the payload's parameters are not
    uncertain parameters of the system.
    """

    mass_low: Float[Array, ""]
    mass_high: Float[Array, ""]
    com_offset: Float[Array, ""]
    q0_spread: Float[Array, ""]
    payload: str = eqx.field(static=True)

    def __init__(
        self, mass_range=(0.0, 3.0), com_offset=0.1, q0_spread=0.05, payload="payload"
    ):
        dtype = jnp.result_type(float)
        self.mass_low, self.mass_high = (jnp.asarray(v, dtype) for v in mass_range)
        self.com_offset = jnp.asarray(com_offset, dtype)
        self.q0_spread = jnp.asarray(q0_spread, dtype)
        self.payload = payload

    def __call__(self, key, index, system, controller) -> Sample:
        del index
        names = list(system.parameter_names)
        wanted = parameter_names(self.payload)
        missing = [n for n in wanted if n not in names]
        if missing:
            raise ValueError(f"PayloadSampler: {missing} are not uncertain parameters.")
        km, kc, kq = jax.random.split(key, 3)
        dtype = system.real.dtype
        mass = jax.random.uniform(km, (), dtype, self.mass_low, self.mass_high)
        com = self.com_offset * jax.random.uniform(kc, (3,), dtype, -1.0, 1.0)
        theta = system.real.at[jnp.asarray([names.index(n) for n in wanted])].set(
            _point_payload(mass, com)
        )
        qd = controller.trajectory.derivatives(0.0)[0]
        q0 = qd + self.q0_spread * jax.random.uniform(kq, (system.dof,), dtype, -1.0, 1.0)
        return Sample(q0=q0, p0=jnp.zeros(system.dof, dtype), theta=theta)
