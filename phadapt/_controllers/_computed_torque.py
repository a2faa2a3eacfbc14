"""Non-adaptive model-based laws with the nominal model: computed torque and PD plus
feedforward (classical alternatives, not from the paper), in the same harness.

Both use only the nominal parameters (``M0, C0, D0, rho0``: the model of eq. (25) at
``z = 0``) and carry no adaptive state, so with a wrong model the tracking error does not
vanish, as for the paper's non-adaptive law (30) (Fig. 2). ``C`` is the Christoffel
matrix (`phadapt.coriolis`).
"""

from typing import Literal

import equinox as eqx

from .._systems import MechanicalSystem, coriolis
from ._base import (
    AbstractNominalLaw,
    AbstractStandardNominalLaw,
    controller_fields,
    ph_lyapunov_and_rate,
)
from ._gains import Gains
from ._trajectory import AbstractTrajectory


class ComputedTorque(AbstractNominalLaw):
    """Computed torque (inverse dynamics) with the nominal model::

        u = M0(q) (qd'' - Kd' ybar - Kp' qbar) + C0(q, q') q' + D0(q, q') q' + rho0(q).

    With an exact model the error obeys ``qbar'' + Kd' qbar' + Kp' qbar = 0``.

    No Lyapunov certificate holds with a wrong model; `lyapunov` is the default error
    energy (36) (with no estimation term), reported but not guaranteed to decrease.

    **Arguments:** `system`, `trajectory`, `gains` as `AbstractNominalLaw`, and

    - `outer_loop`: how the acceleration gains ``Kp', Kd'`` come from `gains`:
      ``"torque"`` (default; matched stiffness and damping): ``Kp' = M0(q)^{-1} Kp``,
      ``Kd' = M0(q)^{-1} Kd``, so the feedback torque is exactly ``-Kp qbar - Kd ybar`` as
      in the PH laws and ``u = M0 qd'' + C0 q' + D0 q' + rho0 - Kp qbar - Kd ybar``;
      ``"acceleration"``: ``Kp' = Kp``, ``Kd' = Kd`` in 1/s^2 and 1/s (the textbook form:
      decoupled, linear error dynamics for an exact model).

    **Raises:** `ValueError` for an unknown `outer_loop`, or gains or a trajectory that do
    not fit the system.
    """

    trajectory: AbstractTrajectory
    gains: Gains
    dof: int = eqx.field(static=True)
    num_parameters: int = eqx.field(static=True)
    outer_loop: Literal["torque", "acceleration"] = eqx.field(static=True)

    def __init__(self, system: MechanicalSystem, trajectory, gains: Gains, outer_loop="torque"):
        fields = controller_fields(system, trajectory, gains)
        self.trajectory, self.gains, self.dof, self.num_parameters = fields
        self.outer_loop = outer_loop

    def __check_init__(self):
        if self.outer_loop not in ("torque", "acceleration"):
            raise ValueError(
                f"`outer_loop` must be 'torque' or 'acceleration', got {self.outer_loop!r}."
            )

    def control(self, system, t, q, y, zhat):
        qd, qd1, qd2 = self.trajectory.derivatives(t)
        theta = system.nominal
        mass = system.mass(q, theta)
        feedback = self.gains.kp @ (q - qd) + self.gains.kd @ (y - qd1)
        if self.outer_loop == "acceleration":
            inertial = mass @ (qd2 - feedback)
        else:
            inertial = mass @ qd2 - feedback
        u = (
            inertial
            + coriolis(system, theta, q, y, y)
            + system.damping_matrix(q, y, theta) @ y
            + system.rho(q, theta)
        )
        return u, zhat

    def lyapunov_and_rate(self, system, t, q, p, zhat, rates):
        return ph_lyapunov_and_rate(self, system, t, q, p, zhat, rates)


class PDPlusFeedforward(AbstractStandardNominalLaw):
    """PD plus model feedforward (Paden-Panja) with the nominal model::

        u = M0(q) qd'' + C0(q, q') qd' + D0(q, q') qd' + rho0(q) - Kp qbar - Kd ybar.

    Same stiffness ``Kp`` and damping ``Kd`` as the PH laws. With an exact model the
    error energy ``1/2 ybar^T M ybar + 1/2 qbar^T Kp qbar`` (which is (36) without the
    estimation term, since ``pbar = M ybar``) obeys the balance (38) exactly,
    ``dH/dt = -ybar^T (D + Kd) ybar``; with a wrong model it does not.

    **Arguments:** `system`, `trajectory`, `gains` as `AbstractNominalLaw`.

    **Raises:** as `AbstractNominalLaw`.
    """

    def control(self, system, t, q, y, zhat):
        qd, qd1, qd2 = self.trajectory.derivatives(t)
        theta = system.nominal
        u = (
            system.mass(q, theta) @ qd2
            + coriolis(system, theta, q, y, qd1)
            + system.damping_matrix(q, y, theta) @ qd1
            + system.rho(q, theta)
            - self.gains.kp @ (q - qd)
            - self.gains.kd @ (y - qd1)
        )
        return u, zhat

    def lyapunov_and_rate(self, system, t, q, p, zhat, rates):
        return ph_lyapunov_and_rate(self, system, t, q, p, zhat, rates)
