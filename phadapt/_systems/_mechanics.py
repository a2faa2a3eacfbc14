"""Terms of the Euler-Lagrange form of the mechanics, by autodiff of the user's M(q)."""

import jax

from .._custom_types import ParamVector, Vector
from ._system import MechanicalSystem


def coriolis(
    system: MechanicalSystem, theta: ParamVector, q: Vector, qdot: Vector, v: Vector
) -> Vector:
    """``C(q, q') v`` with the Christoffel symbols of ``M(q)`` for parameters ``theta``::

        C(q, q') v = 1/2 M'[q'] v + 1/2 M'[v] q' - 1/2 d/dq (q'^T M(q) v),

    ``M'[w]`` being the directional derivative of ``M`` along ``w`` (one JVP each). With
    this ``C``, ``M' - 2 C`` is skew-symmetric and ``M q'' + C(q, q') q' = p' + dT/dq``.
    Used by the classical laws (Slotine-Li, computed torque, PD+).

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `theta`: the uncertain parameter values (``system.nominal``, ``system.real`` or an
      estimate).
    - `q`, `qdot`: the configuration and velocity.
    - `v`: the vector ``C`` multiplies.

    **Returns:** the vector ``C(q, q') v``, shape ``(k,)``.
    """
    params = system.params(theta)
    if system.mass_action is not None:  # O(k) products, no k x k matrix (MechanicalSystem)

        def action(q_, w):
            return system.mass_action(q_, w, params)

        _, rate_v = jax.jvp(lambda q_: action(q_, v), (q,), (qdot,))
        _, rate_qdot = jax.jvp(lambda q_: action(q_, qdot), (q,), (v,))
        grad_cross = jax.grad(lambda q_: qdot @ action(q_, v))(q)
        return 0.5 * (rate_v + rate_qdot - grad_cross)

    def mass_of(q_):
        return system.mass_matrix(q_, params)

    _, rate_along_qdot = jax.jvp(mass_of, (q,), (qdot,))
    _, rate_along_v = jax.jvp(mass_of, (q,), (v,))
    grad_cross = jax.grad(lambda q_: qdot @ mass_of(q_) @ v)(q)
    return 0.5 * (rate_along_qdot @ v + rate_along_v @ qdot - grad_cross)


def inverse_dynamics(system: MechanicalSystem, theta: ParamVector, q, qdot, qddot, v=None):
    """``tau = M(q) q'' + C(q, q') v + D(q, q') v + rho(q)``, ``v = q'`` by default: the
    input that produces ``q''`` (eq. (12)-(13) with ``p = M q'``; ``C`` the Christoffel
    matrix of `coriolis`). With another `v` (Slotine-Li's ``q_r'``) it is the reference
    torque of a passivity-based law.

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `theta`: the uncertain parameter values.
    - `q`, `qdot`, `qddot`: one sample, shape ``(k,)`` each.
    - `v`: the velocity that ``C`` and ``D`` multiply (default `qdot`).

    **Returns:** ``tau``, shape ``(k,)``.
    """
    v = qdot if v is None else v
    params = system.params(theta)
    inertial = (
        system.mass_matrix(q, params) @ qddot
        if system.mass_action is None
        else system.mass_action(q, qddot, params)
    )
    return (
        inertial
        + coriolis(system, theta, q, qdot, v)
        + system.damping(q, qdot, params) @ v
        + system.rho(q, theta)
    )
