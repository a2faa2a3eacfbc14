"""The Slotine-Li adaptive controller (METHOD.md, last section), in the same harness.

Not from the paper: the classical alternative it is compared against. With the sliding
variable ``s = ybar + Lambda qbar`` and the reference velocity ``q_r' = qd' - Lambda qbar``::

    u      = Y(q, q', q_r', q_r'') theta_hat - K s,     theta_hat = nominal + zhat
    zhat'  = -Gamma Y^T s

where ``Y theta = M(q) q_r'' + C(q, q') q_r' + D(q, q') q_r' + rho(q)`` with the
Christoffel ``C`` (so that ``M' - 2 C`` is skew). ``Y`` comes from autodiff of the user's
``M``, ``D`` and ``V``, like the paper's regressor (31).

Gains of matched stiffness and damping: from `Gains` (``kp``, ``kd``, ``ka``),

    K = Kd,   Lambda = Kd^{-1} Kp,   Gamma = Ka,

so that ``K s = Kd ybar + Kp qbar``: at the same state the feedback torque is that of
the PH laws (30) and (33).
"""

import jax
import jax.numpy as jnp

from .._custom_types import Matrix, Regressor, Scalar, Vector
from .._systems import inverse_dynamics, parameter_covector, solve_spd
from ._base import AbstractStandardAdaptiveLaw, parameter_jacobian
from ._gains import Gains
from ._trajectory import AbstractTrajectory


def sliding_gains(gains: Gains) -> tuple[Matrix, Matrix]:
    """``(K, Lambda) = (Kd, Kd^{-1} Kp)``: the matched map of the module docstring."""
    return gains.kd, jnp.linalg.solve(gains.kd, gains.kp)


def reference_signals(trajectory: AbstractTrajectory, gains: Gains, t, q, y):
    """``(s, q_r', q_r'')``: ``s = ybar + Lambda qbar``, ``q_r' = qd' - Lambda qbar``,
    ``q_r'' = qd'' - Lambda ybar``."""
    qd, qd1, qd2 = trajectory.derivatives(t)
    _, lam = sliding_gains(gains)
    qbar, ybar = q - qd, y - qd1
    return ybar + lam @ qbar, qd1 - lam @ qbar, qd2 - lam @ ybar


def reference_torque(system, theta, trajectory, gains, t, q, y) -> Vector:
    """``Y(q, q', q_r', q_r'') theta = M q_r'' + C(q, q') q_r' + D(q, q') q_r' + rho(q)``,
    with ``q_r' = q_d' - Lambda qbar``, ``q_r'' = q_d'' - Lambda ybar`` and
    ``Lambda = Kd^{-1} Kp``: the Slotine-Li reference torque.

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `theta`: the model parameter values.
    - `trajectory`, `gains`, `t`, `q`, `y`: the desired motion, gains, time,
      configuration and measured velocity.

    **Returns:** the torque, shape ``(k,)``.
    """
    _, qr1, qr2 = reference_signals(trajectory, gains, t, q, y)
    return inverse_dynamics(system, theta, q, y, qr2, v=qr1)


def slotine_li_regressor(system, trajectory, gains, t, q, y) -> Regressor:
    """The Slotine-Li regressor ``Y``: ``d/dtheta`` of `reference_torque` (exact under
    A.4, where the reference torque is affine in the parameters).

    **Arguments:** as `phadapt.regressor`.

    **Returns:** ``Y``, shape ``(k, m)``.
    """
    return parameter_jacobian(reference_torque, system, trajectory, gains, t, q, y)


class SlotineLi(AbstractStandardAdaptiveLaw):
    """The Slotine-Li adaptive controller (not from the paper; for comparison)::

        u = Y theta_hat - K s,   zhat' = -Gamma Y^T s,   theta_hat = nominal + zhat,

    with ``s = ybar + Lambda qbar``, ``K = Kd``, ``Lambda = Kd^{-1} Kp``, ``Gamma = Ka``, so
    ``K s = Kd ybar + Kp qbar`` (gains matched to the PH law). ``Y`` is
    `slotine_li_regressor`, from autodiff of the user's ``M``, ``D``, ``V``.

    Its certificate (`lyapunov`) is::

        V = 1/2 s^T M(q) s + qbar^T Kp qbar + 1/2 zbar^T Ka^{-1} zbar,   zbar = zhat - z,

    with the plant's real ``M``. Along every closed-loop solution, exactly (not only as
    a bound)::

        dV/dt = -s^T D s - ybar^T Kd ybar - qbar^T Kp Kd^{-1} Kp qbar  <= 0,

    because the error dynamics are ``M s' + (C + D + K) s = Y zbar`` and ``M' - 2 C`` is
    skew (`dissipation` returns the negated right-hand side). So ``V`` never increases,
    ``s``, ``qbar``, ``ybar`` are square integrable and, with bounded ``q_d, q_d', q_d''``,
    ``qbar, ybar -> 0`` (Barbalat). Parameter convergence needs ``Y`` persistently
    exciting. In a `ClosedLoopSolution` of this law, ``lyapunov`` is ``V``,
    ``dissipation`` is ``-dV/dt`` above and ``energy_residual`` their balance (zero).

    **Arguments:** `system`, `trajectory`, `gains`, `adaptation` as `AbstractAdaptiveLaw`
    (`DeadZone` acts on ``s``).

    **Raises:** as `AbstractAdaptiveLaw`.
    """

    def control(self, system, t, q, y, zhat):
        if system.fast_paths.inertia_covector is not None:
            # Y^T s written out by the system (the robots' chains), no reverse pass:
            # s^T C(q, y) qr' = 1/2 (s^T M'[y] qr' + s^T M'[qr'] y - y^T M'[s] qr').
            theta = system.nominal + zhat
            y_theta = reference_torque(system, theta, self.trajectory, self.gains, t, q, y)
            s, qr1, qr2 = reference_signals(self.trajectory, self.gains, t, q, y)
            regressor_t_s = parameter_covector(
                system,
                theta,
                q,
                products=((s, qr2),),
                rates=((s, y, 0.5 * qr1), (s, qr1, 0.5 * y), (y, s, -0.5 * qr1)),
                gravity=s,
                damping=((s, y, qr1),),
            )
            tau = -self.gains.ka @ regressor_t_s
            return y_theta - self.gains.kd @ s, self.adapted_rate(system, tau, zhat, s)

        # Y theta_hat and Y^T s from one reverse pass (Y affine in theta under A.4).
        def torque(theta):
            return reference_torque(system, theta, self.trajectory, self.gains, t, q, y)

        y_theta, pullback = jax.vjp(torque, system.nominal + zhat)
        s, _, _ = reference_signals(self.trajectory, self.gains, t, q, y)
        (regressor_t_s,) = pullback(s)
        tau = -self.gains.ka @ regressor_t_s
        return y_theta - self.gains.kd @ s, self.adapted_rate(system, tau, zhat, s)

    def lyapunov(self, system, t, q, p, zhat) -> Scalar:
        mass = system.mass(q, system.real)
        y = solve_spd(mass, p)
        s, _, _ = reference_signals(self.trajectory, self.gains, t, q, y)
        qbar = q - self.trajectory(t)
        return (
            0.5 * s @ mass @ s
            + qbar @ self.gains.kp @ qbar
            + self.adaptation_energy(system, zhat)
        )

    def dissipation(self, system, t, q, y) -> Scalar:
        """``-dV/dt = s^T D s + ybar^T Kd ybar + qbar^T Kp Kd^{-1} Kp qbar`` (real ``D``)."""
        qd, qd1, _ = self.trajectory.derivatives(t)
        s, _, _ = reference_signals(self.trajectory, self.gains, t, q, y)
        qbar, ybar = q - qd, y - qd1
        damping = system.damping_matrix(q, y, system.real)
        kp = self.gains.kp
        return (
            s @ damping @ s
            + ybar @ self.gains.kd @ ybar
            + qbar @ kp @ jnp.linalg.inv(self.gains.kd) @ kp @ qbar
        )
