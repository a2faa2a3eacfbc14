"""The controller family: one abstract base that validates, two abstract kinds.

`AbstractController` declares the fields every law has (the trajectory, the gains, the
system's sizes) as abstract variables; its `__check_init__` checks the gain sizes and the
trajectory's shape. Concrete laws are final and implement only abstract members; the
fields and the constructor are declared in one class (the equinox abstract/final
pattern): the law itself, built with `controller_fields` (and an adaptive law's
`adaptation` with `adaptation_field`, which also checks assumption A.4), or, for the
built-in laws that take no other arguments, `AbstractStandardNominalLaw` and
`AbstractStandardAdaptiveLaw`:

- `AbstractNominalLaw`: no adaptive state, the nominal model (laws (30), computed torque,
  PD+); certificate: the error energy (36) without the estimation term.
- `AbstractAdaptiveLaw`: estimates ``zhat`` of every uncertain parameter, with the
  estimation energy ``1/2 zbar^T Ka^{-1} zbar`` of (36).
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import ParamVector, Scalar, ScalarLike, Vector
from .._systems import MechanicalSystem, check_affine, matvec, quadratic, solve_spd
from ._gains import Gains
from ._robust import AbstractAdaptation, PlainAdaptation
from ._trajectory import AbstractTrajectory, as_trajectory


def controller_fields(
    system: MechanicalSystem, trajectory, gains: Gains
) -> tuple[AbstractTrajectory, Gains, int, int]:
    """``(trajectory, gains, dof, num_parameters)``: the fields every law declares, from
    its constructor's arguments (`AbstractController`), checked for their types.

    **Raises:** `ValueError` if `system` is not a `MechanicalSystem` or `gains` not a
    `Gains`, or the trajectory is not one (`as_trajectory`).
    """
    if not isinstance(system, MechanicalSystem):
        raise ValueError(f"`system` must be a MechanicalSystem, got {type(system).__name__}.")
    if not isinstance(gains, Gains):
        raise ValueError(f"`gains` must be a phadapt.Gains, got {type(gains).__name__}.")
    return as_trajectory(trajectory), gains, system.dof, system.num_parameters


def adaptation_field(
    system: MechanicalSystem, gains: Gains, adaptation: AbstractAdaptation | None
) -> AbstractAdaptation:
    """The `adaptation` field of an adaptive law (`PlainAdaptation` for ``None``), checked
    against the system and the gains; checks assumption A.4 of the system as well, which
    every adaptive law needs.

    **Raises:** `ValueError` if A.4 fails (`check_affine`), or if `adaptation` is not an
    `AbstractAdaptation` or does not fit (`AbstractAdaptation.check_fits`).
    """
    check_affine(system)
    adaptation = PlainAdaptation() if adaptation is None else adaptation
    if not isinstance(adaptation, AbstractAdaptation):
        raise ValueError(
            "`adaptation` must be an AbstractAdaptation (Projection, SigmaModification, "
            f"DeadZone), got {type(adaptation).__name__}."
        )
    adaptation.check_fits(system.num_parameters, gains.ka)
    return adaptation


class AbstractController(eqx.Module):
    """A control law for the closed loop: input ``u`` and adaptive-state rate.

    Every law is built as ``Law(system, trajectory, gains)`` and implements `control`
    (``(u, zhat')`` from the measurements), `lyapunov` and `dissipation` (its certificate:
    H of eq. (36) and ``-dH/dt`` of eq. (38) for the PH laws), `estimates` and
    `num_adaptive_states`. Gains are ordinary array fields: new gains do not recompile.

    A concrete law declares the fields ``trajectory: AbstractTrajectory``,
    ``gains: Gains``, ``dof: int`` and ``num_parameters: int`` (the last two static) and
    sets them in its ``__init__`` from `controller_fields`.

    **Arguments:**

    - `system`: the `MechanicalSystem` the controller knows (it uses the nominal values).
    - `trajectory`: the desired motion, an `AbstractTrajectory` or a function
      ``t -> q_d(t)``.
    - `gains`: a `Gains` (``Kp``, ``Kd``; ``Ka`` for adaptive laws).

    **Raises:** `ValueError` if the gains or the trajectory do not fit the system, or (for
    an adaptive law) if assumption A.4 fails (`check_affine`).
    """

    trajectory: eqx.AbstractVar[AbstractTrajectory]
    gains: eqx.AbstractVar[Gains]
    dof: eqx.AbstractVar[int]
    num_parameters: eqx.AbstractVar[int]
    #: Whether the law estimates the uncertain parameters (then ``Ka`` is checked).
    adaptive: eqx.AbstractClassVar[bool]

    def __check_init__(self):
        k, m = self.dof, self.num_parameters
        if self.gains.kp.shape != (k, k):
            raise ValueError(
                f"`kp` and `kd` must be ({k}, {k}) for dof={k}, got {self.gains.kp.shape}."
            )
        if self.adaptive and self.gains.ka.shape != (m, m):
            raise ValueError(
                f"`ka` must be ({m}, {m}) for the {m} uncertain parameters, "
                f"got {self.gains.ka.shape}."
            )
        qd = jax.eval_shape(self.trajectory, 0.0)
        if qd.shape != (k,):
            raise ValueError(
                f"The desired trajectory returns shape {qd.shape}; dof={k} needs ({k},)."
            )

    #: What becomes of the certificate (38): "exact", "inequality" (``dH/dt <=
    #: -dissipation``) or "none" (not a guarantee); see `phadapt._controllers._robust`.
    @property
    def balance(self) -> str:
        return "exact"

    def project(self, system: MechanicalSystem, zhat: ParamVector) -> ParamVector:
        """The estimate kept after a discrete (sampled) update; identity by default."""
        return zhat

    @abc.abstractmethod
    def num_adaptive_states(self, system: MechanicalSystem) -> int:
        """How many adaptive states (``zhat``) the controller carries."""

    @abc.abstractmethod
    def control(
        self, system: MechanicalSystem, t: ScalarLike, q: Vector, y: Vector, zhat: ParamVector
    ) -> tuple[Vector, ParamVector]:
        """``(u, zhat')`` from the measured ``q``, ``y = q'`` and the estimates."""

    @abc.abstractmethod
    def adaptation_energy(self, system: MechanicalSystem, zhat: ParamVector) -> Scalar:
        """The estimation term of the Lyapunov function (36), zero if non-adaptive."""

    @abc.abstractmethod
    def estimates(self, system: MechanicalSystem, zhat: ParamVector) -> ParamVector:
        """The physical parameter values the law uses."""

    @abc.abstractmethod
    def lyapunov(
        self, system: MechanicalSystem, t: ScalarLike, q: Vector, p: Vector, zhat: ParamVector
    ) -> Scalar:
        """The law's Lyapunov function (its certificate), with the plant's real parameters."""

    @abc.abstractmethod
    def dissipation(
        self, system: MechanicalSystem, t: ScalarLike, q: Vector, y: Vector
    ) -> Scalar:
        """``-dH/dt`` as the law's certificate states it (eq. (38) for the PH laws)."""

    def lyapunov_and_rate(
        self,
        system: MechanicalSystem,
        t: ScalarLike,
        q: Vector,
        p: Vector,
        zhat: ParamVector,
        rates: tuple[Vector, Vector, ParamVector],
    ) -> tuple[Scalar, Scalar]:
        """``(H, dH/dt)``: the `lyapunov` value and its rate along the closed loop's flow,
        `rates` being ``(q', p', zhat')`` there (``q' = M(q)^{-1} p``, real parameters).
        By default one JVP of `lyapunov` in the direction ``(1, q', p', zhat')``."""
        t = jnp.asarray(t, q.dtype)
        return jax.jvp(
            lambda t_, q_, p_, z_: self.lyapunov(system, t_, q_, p_, z_),
            (t, q, p, zhat),
            (jnp.ones((), q.dtype), *rates),
        )


def ph_lyapunov(controller: AbstractController, system, t, q, p, zhat) -> Scalar:
    """`controller`'s `lyapunov` (the other arguments as there): H of eq. (36), with the
    plant's real parameters::

        H = 1/2 pbar^T M^{-1} pbar + 1/2 qbar^T Kp qbar + 1/2 zbar^T Ka^{-1} zbar,

    ``pbar = p - M(q) qd'``; the last term is the controller's `adaptation_energy`.
    """
    qd, qd1, _ = controller.trajectory.derivatives(t)
    mass = system.mass(q, system.real)
    pbar = p - matvec(mass, qd1)
    qbar = q - qd
    return (
        0.5 * pbar @ solve_spd(mass, pbar)
        + 0.5 * quadratic(qbar, controller.gains.kp, qbar)
        + controller.adaptation_energy(system, zhat)
    )


def ph_lyapunov_and_rate(
    controller: AbstractController, system, t, q, p, zhat, rates
) -> tuple[Scalar, Scalar]:
    """`controller`'s `lyapunov_and_rate` (the other arguments as there): H of eq. (36)
    and its rate along the flow, written out rather than by a JVP through ``M(q)^{-1}``:
    with ``q' = M^{-1} p``, ``pbar = M ybar``, so

        H = 1/2 ybar^T M ybar + 1/2 qbar^T Kp qbar + adaptation energy,
        dH/dt = ybar^T (p' - M qd'' - 1/2 M'[q'] (q' + qd')) + qbar^T Kp ybar
              + d/dt adaptation energy

    (``d pbar/dt = p' - M'[q'] qd' - M qd''``, ``d M^{-1}/dt = -M^{-1} M'[q'] M^{-1}``).
    Where the system has a `mass_action` (the robots' chains) no ``k x k`` matrix is
    formed or differentiated."""
    qdot, pdot, zhat_dot = rates
    qd, qd1, qd2 = controller.trajectory.derivatives(t)
    params = system.params(system.real)
    qbar, ybar = q - qd, qdot - qd1
    if system.fast_paths.mass_action is not None:

        def action(q_, v):
            return system.fast_paths.mass_action(q_, v, params)

        momentum_error = action(q, ybar)
        inertial = action(q, qd2)
        _, rate = jax.jvp(lambda q_: action(q_, qdot + qd1), (q,), (qdot,))
    else:
        mass, mass_rate = jax.jvp(lambda q_: system.mass_matrix(q_, params), (q,), (qdot,))
        momentum_error, inertial = matvec(mass, ybar), matvec(mass, qd2)
        rate = matvec(mass_rate, qdot + qd1)
    kp = controller.gains.kp
    energy, energy_rate = jax.jvp(
        lambda z: controller.adaptation_energy(system, z), (zhat,), (zhat_dot,)
    )
    value = 0.5 * ybar @ momentum_error + 0.5 * quadratic(qbar, kp, qbar) + energy
    power = (
        ybar @ (pdot - inertial - 0.5 * rate)
        + qbar @ matvec(0.5 * (kp + kp.T), ybar)
        + energy_rate
    )
    return value, power


def ph_dissipation(controller: AbstractController, system, t, q, y) -> Scalar:
    """`controller`'s `dissipation` (the other arguments as there): ``ybar^T (D + Kd)
    ybar`` with the plant's real damping, ``-dH/dt`` by eq. (38)."""
    ybar = y - controller.trajectory.derivatives(t)[1]
    total = system.damping_matrix(q, y, system.real) + controller.gains.kd
    return ybar @ (0.5 * (total + total.T)) @ ybar


class AbstractNominalLaw(AbstractController):
    """A law on the nominal model alone: no adaptive state, estimates fixed at nominal.

    Its `lyapunov` is the error energy (36) without the estimation term and `dissipation`
    the rate eq. (38) would give; with a wrong model neither is a guarantee. Subclasses
    implement `control`; their `lyapunov_and_rate` is the JVP of `lyapunov` unless they
    write the rate out (the built-in laws do, with `ph_lyapunov_and_rate`).

    **Arguments:**

    - `system`: the `MechanicalSystem` the controller knows (it uses the nominal values).
    - `trajectory`: the desired motion, an `AbstractTrajectory` or a function
      ``t -> q_d(t)``.
    - `gains`: a `Gains` (``Kp``, ``Kd``; ``Ka`` for adaptive laws).

    **Raises:** `ValueError` if the gains or the trajectory do not fit the system.
    """

    adaptive: ClassVar[bool] = False

    @property
    def balance(self) -> str:
        # With a wrong model neither the balance (38) nor the bound (45) is a guarantee.
        return "none"

    def num_adaptive_states(self, system):
        return 0

    def adaptation_energy(self, system, zhat):
        return jnp.zeros((), zhat.dtype)

    def estimates(self, system, zhat):
        return system.nominal

    def lyapunov(self, system, t, q, p, zhat):
        return ph_lyapunov(self, system, t, q, p, zhat)

    def dissipation(self, system, t, q, y):
        return ph_dissipation(self, system, t, q, y)


class AbstractAdaptiveLaw(AbstractController):
    """A law that estimates every uncertain parameter: ``theta_hat = nominal + zhat``.

    Its estimation energy is ``1/2 zbar^T Ka^{-1} zbar`` (the last term of (36)),
    ``zbar = zhat - z``. Subclasses implement `control`, `lyapunov` and `dissipation`,
    and declare an ``adaptation: AbstractAdaptation`` field besides the common ones, set
    from `adaptation_field`. Built as ``Law(system, trajectory, gains, adaptation=None)``.

    **Arguments:**

    - `system`: the `MechanicalSystem` the controller knows (it uses the nominal values).
    - `trajectory`: the desired motion, an `AbstractTrajectory` or a function
      ``t -> q_d(t)``.
    - `gains`: a `Gains` (``Kp``, ``Kd``; ``Ka`` for adaptive laws).
    - `adaptation`: an `AbstractAdaptation`: `PlainAdaptation` (the law as written, the
      default), `Projection`, `SigmaModification` or `DeadZone`.

    **Raises:** `ValueError` if the gains or the trajectory do not fit the system, if
    assumption A.4 fails (`check_affine`), or if the `adaptation` does not fit: bounds or
    a prior that are not one value per uncertain parameter, or a `Projection` with a
    (concrete) ``Ka`` that is not diagonal.
    """

    adaptation: eqx.AbstractVar[AbstractAdaptation]
    adaptive: ClassVar[bool] = True

    @property
    def balance(self) -> str:
        return self.adaptation.balance

    def project(self, system, zhat):
        return self.adaptation.project(zhat, system.nominal)

    def adapted_rate(self, system, tau, zhat, error):
        """``zhat'`` from the raw update `tau` through the law's `adaptation`."""
        return self.adaptation.rate(tau, zhat, system.nominal, self.gains.ka, error)

    def num_adaptive_states(self, system):
        return system.num_parameters

    def adaptation_energy(self, system, zhat):
        """``1/2 zbar^T Ka^{-1} zbar``, ``zbar = zhat - z``: the estimation term of (36)."""
        zbar = zhat - system.parameter_error
        # Ka^{-1} depends on the gains only: under vmap it is formed once, not solved per
        # member and saved time.
        return 0.5 * quadratic(zbar, jnp.linalg.inv(self.gains.ka), zbar)

    def estimates(self, system, zhat):
        return system.nominal + zhat


class AbstractStandardNominalLaw(AbstractNominalLaw):
    """A nominal law built as ``Law(system, trajectory, gains)`` with no fields of its
    own: the common fields and their constructor in one class, for the built-in laws
    (subclasses implement `control` and are final)."""

    trajectory: AbstractTrajectory
    gains: Gains
    dof: int = eqx.field(static=True)
    num_parameters: int = eqx.field(static=True)

    def __init__(self, system: MechanicalSystem, trajectory, gains: Gains):
        fields = controller_fields(system, trajectory, gains)
        self.trajectory, self.gains, self.dof, self.num_parameters = fields


class AbstractStandardAdaptiveLaw(AbstractAdaptiveLaw):
    """An adaptive law built as ``Law(system, trajectory, gains, adaptation=None)`` with
    no fields of its own: the common fields, the `adaptation` and their constructor in one
    class, for the built-in laws (subclasses implement `control`, `lyapunov` and
    `dissipation` and are final)."""

    trajectory: AbstractTrajectory
    gains: Gains
    dof: int = eqx.field(static=True)
    num_parameters: int = eqx.field(static=True)
    adaptation: AbstractAdaptation

    def __init__(
        self,
        system: MechanicalSystem,
        trajectory,
        gains: Gains,
        adaptation: AbstractAdaptation | None = None,
    ):
        fields = controller_fields(system, trajectory, gains)
        self.trajectory, self.gains, self.dof, self.num_parameters = fields
        self.adaptation = adaptation_field(system, gains, adaptation)


def parameter_jacobian(torque, system, trajectory, gains, t, q, y):
    """``d torque / d theta`` at the nominal parameters: the regressor of an input that is
    affine in the parameters under A.4 (``torque(system, theta, trajectory, gains, t, q,
    y)``, e.g. (30) for eq. (31))."""
    return jax.jacfwd(lambda th: torque(system, th, trajectory, gains, t, q, y))(system.nominal)
