"""The paper's laws: the tracking input (30), the regressor (31) and the adaptive law
(33)-(34)."""

import jax

from .._custom_types import ParamVector, Regressor, ScalarLike, Vector
from .._systems import MechanicalSystem, matvec, parameter_covector, quadratic
from ._base import (
    AbstractStandardAdaptiveLaw,
    AbstractStandardNominalLaw,
    parameter_jacobian,
    ph_dissipation,
    ph_lyapunov,
    ph_lyapunov_and_rate,
)
from ._gains import Gains
from ._trajectory import AbstractTrajectory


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

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `theta`: the model parameter values (``system.nominal`` gives ``u0`` of (33)).
    - `trajectory`, `gains`, `t`, `q`, `y`: the desired motion, gains, time,
      configuration and measured velocity ``y = q'``.

    **Returns:** ``u``, shape ``(k,)``.
    """
    qd, qd1, qd2 = trajectory.derivatives(t)
    params = system.params(theta)
    qbar = q - qd
    ybar = y - qd1
    if system.fast_paths.inertial_torque is not None:  # one recursion (the robots' chains)
        model = system.fast_paths.inertial_torque(q, qd2, qd1, 0.5 * (qd1 + y), params)
        return (
            model
            + matvec(system.damping(q, y, params), qd1)
            - matvec(gains.kp, qbar)
            - matvec(gains.kd, ybar)
        )
    inertial, rate, grad_kinetic_qd1 = _mass_products(system, params, q, qd1, qd2, qd1 + y)
    coriolis_like = (
        -0.5 * grad_kinetic_qd1 + 0.5 * rate + matvec(system.damping(q, y, params), qd1)
    )
    return (
        inertial
        + coriolis_like
        + system.rho(q, theta)
        - matvec(gains.kp, qbar)
        - matvec(gains.kd, ybar)
    )


def _mass_products(system: MechanicalSystem, params, q, u, a, w):
    """``(M a, M'[u] w, d/dq (u^T M u))``, the products of ``M`` that (30) needs.

    From ``M`` itself (one JVP gives ``M`` and ``M'[u]``, one gradient), or, where the
    system has a `mass_action`, from that: ``M'[u] w`` is the JVP of ``q -> M(q) w`` along
    ``u``, and no ``k x k`` matrix is formed or differentiated."""
    if system.fast_paths.mass_action is None:

        def mass_of(q_):
            return system.mass_matrix(q_, params)

        mass, mass_rate = jax.jvp(mass_of, (q,), (u,))
        grad_kinetic = jax.grad(lambda q_: quadratic(u, mass_of(q_), u))(q)
        return matvec(mass, a), matvec(mass_rate, w), grad_kinetic

    def action(q_, v):
        return system.fast_paths.mass_action(q_, v, params)

    _, rate = jax.jvp(lambda q_: action(q_, w), (q,), (u,))
    if system.fast_paths.mass_form_gradient is not None:
        grad_kinetic = system.fast_paths.mass_form_gradient(q, u, u, params)
    else:
        grad_kinetic = jax.grad(lambda q_: u @ action(q_, u))(q)
    return action(q, a), rate, grad_kinetic


def regressor_transpose(
    system: MechanicalSystem,
    trajectory: AbstractTrajectory,
    t: ScalarLike,
    q: Vector,
    y: Vector,
    v: Vector,
    theta: ParamVector | None = None,
) -> ParamVector:
    """``Delta(q, y, t)^T v`` of eq. (31) as one gradient: under A.4, ``v^T u`` of (30)
    is, in the parameters,

        v^T M qd'' + 1/2 v^T M'[qd'] (qd' + y) - 1/2 qd'^T M'[v] qd' + v^T D qd' + v^T rho,

    so ``Delta^T v`` is `parameter_covector` of those terms (``O(k)`` products where the
    system has an `inertia_covector`, autodiff otherwise), no ``k x m`` matrix formed.

    **Arguments:**

    - `system`, `trajectory`, `t`, `q`, `y`: as `regressor`.
    - `v`: the vector to contract with (``ybar`` in (34)).
    - `theta`: where to take the gradient (default the nominal values; under A.4 it is
      the same everywhere).

    **Returns:** ``Delta^T v``, shape ``(m,)``.
    """
    _, qd1, qd2 = trajectory.derivatives(t)
    return parameter_covector(
        system,
        system.nominal if theta is None else theta,
        q,
        products=((v, qd2),),
        rates=((v, qd1, 0.5 * (qd1 + y)), (qd1, v, -0.5 * qd1)),
        gravity=v,
        damping=((v, y, qd1),),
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

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `trajectory`: the desired motion (an `AbstractTrajectory`).
    - `gains`: a `Gains`.
    - `t`, `q`, `y`: the time, the configuration and the measured velocity ``y = q'``.

    **Returns:** ``Delta``, shape ``(k, m)`` (columns: ``system.parameter_names``).
    """
    return parameter_jacobian(tracking_input, system, trajectory, gains, t, q, y)


class NominalTracking(AbstractStandardNominalLaw):
    """The tracking input (30) with the nominal parameters, no adaptation (paper Fig. 2).

    **Arguments:** `system`, `trajectory`, `gains` as `AbstractNominalLaw`.

    **Raises:** as `AbstractNominalLaw`.
    """

    def control(self, system, t, q, y, zhat):
        u = tracking_input(system, system.nominal, self.trajectory, self.gains, t, q, y)
        return u, zhat

    def lyapunov_and_rate(self, system, t, q, p, zhat, rates):
        return ph_lyapunov_and_rate(self, system, t, q, p, zhat, rates)


class AdaptivePH(AbstractStandardAdaptiveLaw):
    """The adaptive tracking law (33) with the adaptation law (34)::

        u = u0(q, y, t) + Delta(q, y, t) zhat,    zhat' = -Ka Delta^T ybar.

    Its certificate is H of eq. (36), whose rate is ``-ybar^T (D + Kd) ybar``, eq. (38),
    exactly (`ClosedLoopSolution.energy_residual` checks it pointwise). ``adaptation=``
    modifies (34) (`Projection`, `SigmaModification`, `DeadZone` on ``ybar``; see
    `phadapt._controllers._robust` for what remains of (38)).

    **Arguments:** `system`, `trajectory`, `gains`, `adaptation` as `AbstractAdaptiveLaw`.

    **Raises:** as `AbstractAdaptiveLaw`.
    """

    def control(self, system, t, q, y, zhat):
        if system.fast_paths.inertia_covector is not None:
            # Delta^T ybar written out by the system (the robots' chains): no reverse pass.
            theta = system.nominal + zhat
            u = tracking_input(system, theta, self.trajectory, self.gains, t, q, y)
            ybar = y - self.trajectory.derivatives(t)[1]
            covector = regressor_transpose(system, self.trajectory, t, q, y, ybar, theta)
            tau = -matvec(self.gains.ka, covector)
            return u, self.adapted_rate(system, tau, zhat, ybar)

        # Under A.4, u0 + Delta zhat equals the exact-model input (30) at the estimate
        # nominal + zhat, and Delta^T ybar is that input's VJP: one reverse pass gives
        # both, with no Jacobian formed.
        def exact_input(theta):
            return tracking_input(system, theta, self.trajectory, self.gains, t, q, y)

        u, pullback = jax.vjp(exact_input, system.nominal + zhat)
        ybar = y - self.trajectory.derivatives(t)[1]
        (regressor_t_ybar,) = pullback(ybar)
        tau = -matvec(self.gains.ka, regressor_t_ybar)
        return u, self.adapted_rate(system, tau, zhat, ybar)

    def lyapunov(self, system, t, q, p, zhat):
        return ph_lyapunov(self, system, t, q, p, zhat)

    def lyapunov_and_rate(self, system, t, q, p, zhat, rates):
        return ph_lyapunov_and_rate(self, system, t, q, p, zhat, rates)

    def dissipation(self, system, t, q, y):
        return ph_dissipation(self, system, t, q, y)
