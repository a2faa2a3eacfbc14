"""Written-out model terms a system may carry besides ``M(q)`` and ``V(q)``."""

import equinox as eqx

from .._custom_types import (
    InertiaCovectorFn,
    InertialTorqueFn,
    MassActionFn,
    MassFormGradientFn,
)


def _check_callable(fn, name: str, signature: str) -> None:
    if fn is not None and not callable(fn):
        raise ValueError(f"`{name}` must be a function {signature}, got {type(fn).__name__}.")


class RobotDynamics(eqx.Module):
    """Recursions that replace autodiff through ``M(q)`` (the robots' chains, Featherstone
    Sec. 5.3): each is optional, and where one is given the plant and the laws use it in
    ``O(k)`` instead of forming and differentiating a ``k x k`` matrix. Omitted, they use
    `MechanicalSystem.mass_matrix` and `potential` (bit for bit as without this object).
    Each one given is checked against the system's own ``M`` and ``V`` when the
    `MechanicalSystem` is built (`phadapt._systems._validation`).

    **Arguments:**

    - `mass_action`: ``(q, v, params) -> M(q) v``. The products of ``M``, ``M'[v]`` and
      ``d/dq (v^T M v)`` with vectors (`hamiltonian_gradient_q`, `tracking_input`,
      `coriolis`) differentiate it instead of ``M``.
    - `mass_form_gradient`: ``(q, x, y, params) -> d/dq (x^T M(q) y)`` (one motion cross
      product per joint on a chain). The plant's ``dH/dq`` and the kinetic-energy
      gradients of (30) and `coriolis` come from it rather than from a reverse pass.
    - `inertia_covector`: ``(q, products, rates, gravity, params) -> Params``, the
      gradient in ``params`` (a dict like ``params``) of
      ``sum_{(x, y) in products} x^T M(q) y + sum_{(x, u, y) in rates} x^T M'[u] y +
      gravity^T rho(q)`` (``gravity`` a vector or ``None``). The adaptive laws take
      ``Delta^T ybar`` of (34) (and Slotine-Li's ``Y^T s``) from it (`parameter_covector`).
    - `inertial_torque`: ``(q, a, u, w, params) -> M(q) a + M'[u] w - 1/2 d/dq (u^T M(q)
      u) + rho(q)``: the model terms of the tracking input (30) (``a = q_d''``,
      ``u = q_d'``, ``w = (q_d' + y)/2``) as one recursion.

    **Raises:** `ValueError` for an argument that is not a function.
    """

    mass_action: MassActionFn | None = eqx.field(default=None, static=True)
    mass_form_gradient: MassFormGradientFn | None = eqx.field(default=None, static=True)
    inertia_covector: InertiaCovectorFn | None = eqx.field(default=None, static=True)
    inertial_torque: InertialTorqueFn | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        _check_callable(self.mass_action, "mass_action", "(q, v, params) -> M(q) v")
        _check_callable(
            self.mass_form_gradient, "mass_form_gradient", "(q, x, y, params) -> d/dq (x^T M y)"
        )
        _check_callable(
            self.inertia_covector, "inertia_covector", "(q, products, rates, gravity, params)"
        )
        _check_callable(self.inertial_torque, "inertial_torque", "(q, a, u, w, params) -> (k,)")
