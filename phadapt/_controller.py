"""Tracking control laws: the non-adaptive input (30) and the adaptive law (33)-(34)."""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import ParamVector, Regressor, Scalar, ScalarLike, Vector
from ._gains import Gains
from ._system import MechanicalSystem, check_affine, matvec, quadratic, solve_spd
from ._trajectory import AbstractTrajectory, as_trajectory


def tracking_input(
    system: MechanicalSystem,
    theta: ParamVector,
    trajectory: AbstractTrajectory,
    gains: Gains,
    t: ScalarLike,
    q: Vector,
    y: Vector,
) -> Vector:
    """The tracking input of eq. (30) for model parameters ``theta``::

        u = M qd'' - (1/2 [d(M qd')/dq]^T - 1/2 d(M qd')/dq - 1/2 d(M y)/dq - D) qd'
            + rho(q) - Kp qbar - Kd ybar

    Only products of the Jacobians with ``qd'`` are needed, so each comes from one
    JVP or VJP of ``M`` rather than a full ``k x k`` Jacobian:
    ``d(M qd')/dq qd' = M'[qd'] qd'``, ``d(M y)/dq qd' = M'[qd'] y`` and
    ``[d(M qd')/dq]^T qd' = d/dq (qd'^T M qd')``, where ``M'[v]`` is the directional
    derivative of ``M(q)`` along ``v``.
    """
    qd, qd1, qd2 = trajectory.derivatives(t)
    params = system.params(theta)

    def mass_of(q_):
        return system.mass_matrix(q_, params)

    mass, mass_rate_along_qd1 = jax.jvp(mass_of, (q,), (qd1,))
    grad_kinetic_qd1 = jax.grad(lambda q_: quadratic(qd1, mass_of(q_), qd1))(q)
    coriolis_like = (
        -0.5 * grad_kinetic_qd1
        + 0.5 * matvec(mass_rate_along_qd1, qd1 + y)
        + matvec(system.damping(q, y, params), qd1)
    )
    qbar = q - qd
    ybar = y - qd1
    return (
        matvec(mass, qd2)
        + coriolis_like
        + system.rho(q, theta)
        - matvec(gains.kp, qbar)
        - matvec(gains.kd, ybar)
    )


def regressor(
    system: MechanicalSystem,
    trajectory: AbstractTrajectory,
    gains: Gains,
    t: ScalarLike,
    q: Vector,
    y: Vector,
) -> Regressor:
    """The regressor ``Delta(q, y, t)`` of eq. (31): ``d u_exact / d z``.

    Under assumption A.4 the input (30) is affine in the parameters, so its Jacobian
    with respect to them is the regressor, column ``i`` being ``h_i`` of eq. (31).
    """
    return jax.jacfwd(lambda th: tracking_input(system, th, trajectory, gains, t, q, y))(
        system.nominal
    )


class AbstractController(eqx.Module):
    """A control law for the closed loop: input ``u`` and adaptive-state rate."""

    trajectory: eqx.AbstractVar[AbstractTrajectory]
    gains: eqx.AbstractVar[Gains]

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

    def dissipation(
        self, system: MechanicalSystem, t: ScalarLike, q: Vector, y: Vector
    ) -> Scalar:
        """``-dH/dt`` as the certificate states it: ``ybar^T (D + Kd) ybar`` for the PH
        laws, eq. (38), with the plant's real damping. Controllers with another
        Lyapunov function override this together with `lyapunov`."""
        ybar = y - self.trajectory.derivatives(t)[1]
        total = system.damping_matrix(q, y, system.real) + self.gains.kd
        return ybar @ (0.5 * (total + total.T)) @ ybar

    def lyapunov(
        self, system: MechanicalSystem, t: ScalarLike, q: Vector, p: Vector, zhat: ParamVector
    ) -> Scalar:
        """The Lyapunov function H of eq. (36), with the plant's real parameters::

            H = 1/2 pbar^T M^{-1} pbar + 1/2 qbar^T Kp qbar + 1/2 zbar^T Ka^{-1} zbar,

        ``pbar = p - M(q) qd'``. Controllers with another certificate override this.
        """
        qd, qd1, _ = self.trajectory.derivatives(t)
        mass = system.mass(q, system.real)
        pbar = p - matvec(mass, qd1)
        qbar = q - qd
        return (
            0.5 * pbar @ solve_spd(mass, pbar)
            + 0.5 * quadratic(qbar, self.gains.kp, qbar)
            + self.adaptation_energy(system, zhat)
        )

    def estimates(self, system: MechanicalSystem, zhat: ParamVector) -> ParamVector:
        """Physical parameter estimates ``nominal + zhat``."""
        return system.nominal + zhat


def _check_gain_sizes(system: MechanicalSystem, gains: Gains, adaptive: bool) -> None:
    k, m = system.dof, system.num_parameters
    if gains.kp.shape != (k, k):
        raise ValueError(f"`kp` and `kd` must be ({k}, {k}) for dof={k}, got {gains.kp.shape}.")
    if adaptive and gains.ka.shape != (m, m):
        raise ValueError(
            f"`ka` must be ({m}, {m}) for the {m} uncertain parameters "
            f"{list(system.parameter_names)}, got {gains.ka.shape}."
        )


def _check_trajectory(system: MechanicalSystem, trajectory: AbstractTrajectory) -> None:
    qd = jax.eval_shape(trajectory, 0.0)
    if qd.shape != (system.dof,):
        raise ValueError(
            f"The desired trajectory returns shape {qd.shape}; dof={system.dof} needs "
            f"({system.dof},)."
        )


class NominalTracking(AbstractController):
    """The tracking input (30) with the nominal parameters, no adaptation (paper Fig. 2)."""

    trajectory: AbstractTrajectory
    gains: Gains

    def __init__(self, system: MechanicalSystem, trajectory, gains: Gains):
        self.trajectory = as_trajectory(trajectory)
        self.gains = gains
        _check_gain_sizes(system, gains, adaptive=False)
        _check_trajectory(system, self.trajectory)

    def num_adaptive_states(self, system):
        return 0

    def control(self, system, t, q, y, zhat):
        u = tracking_input(system, system.nominal, self.trajectory, self.gains, t, q, y)
        return u, zhat

    def adaptation_energy(self, system, zhat):
        return jnp.zeros((), zhat.dtype)

    def estimates(self, system, zhat):
        return system.nominal


class AdaptivePH(AbstractController):
    """The adaptive tracking law (33) with the adaptation law (34)::

        u = u0(q, y, t) + Delta(q, y, t) zhat,    zhat' = -Ka Delta^T ybar.

    Building it checks assumption A.4 (M, D, rho affine in the uncertain parameters).
    """

    trajectory: AbstractTrajectory
    gains: Gains

    def __init__(self, system: MechanicalSystem, trajectory, gains: Gains):
        self.trajectory = as_trajectory(trajectory)
        self.gains = gains
        _check_gain_sizes(system, gains, adaptive=True)
        _check_trajectory(system, self.trajectory)
        check_affine(system)

    def num_adaptive_states(self, system):
        return system.num_parameters

    def control(self, system, t, q, y, zhat):
        # Under A.4, u0 + Delta zhat equals the exact-model input (30) at the estimate
        # nominal + zhat, and Delta^T ybar is that input's VJP: one reverse pass gives
        # both, with no Jacobian formed.
        def exact_input(theta):
            return tracking_input(system, theta, self.trajectory, self.gains, t, q, y)

        u, pullback = jax.vjp(exact_input, system.nominal + zhat)
        ybar = y - self.trajectory.derivatives(t)[1]
        (regressor_t_ybar,) = pullback(ybar)
        return u, -matvec(self.gains.ka, regressor_t_ybar)

    def adaptation_energy(self, system, zhat):
        zbar = zhat - system.parameter_error
        # Ka^{-1} depends on the gains only: under vmap it is formed once, not solved
        # per batch member and saved time.
        return 0.5 * quadratic(zbar, jnp.linalg.inv(self.gains.ka), zbar)
