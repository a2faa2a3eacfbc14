"""Terms of the Euler-Lagrange form of the mechanics, by autodiff of the user's M(q)."""

import jax
import jax.numpy as jnp

from .._custom_types import Params, ParamVector, Vector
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
    if system.fast_paths.mass_action is not None:  # O(k) products, no k x k matrix

        def action(q_, w):
            return system.fast_paths.mass_action(q_, w, params)

        _, rate_v = jax.jvp(lambda q_: action(q_, v), (q,), (qdot,))
        _, rate_qdot = jax.jvp(lambda q_: action(q_, qdot), (q,), (v,))
        if system.fast_paths.mass_form_gradient is not None:
            grad_cross = system.fast_paths.mass_form_gradient(q, qdot, v, params)
        else:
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
        if system.fast_paths.mass_action is None
        else system.fast_paths.mass_action(q, qddot, params)
    )
    return (
        inertial
        + coriolis(system, theta, q, qdot, v)
        + system.damping(q, qdot, params) @ v
        + system.rho(q, theta)
    )


def inertia_covector_autodiff(
    system: MechanicalSystem, q: Vector, products, rates, gravity, params: Params
) -> Params:
    """What `RobotDynamics.inertia_covector` must return, by autodiff of the user's
    ``M`` and ``V`` (the reference it is checked against): the gradient in `params` of
    ``sum x^T M(q) y + sum x^T M'[u] y + gravity^T rho(q)``."""

    def scalar(params_):
        def mass_of(q_):
            return system.mass_matrix(q_, params_)

        value = jnp.zeros((), q.dtype)
        for x, y in products:
            value = value + x @ mass_of(q) @ y
        for x, u, y in rates:
            value = value + x @ jax.jvp(mass_of, (q,), (u,))[1] @ y
        if gravity is not None:
            value = (
                value + jax.jvp(lambda q_: system.potential(q_, params_), (q,), (gravity,))[1]
            )
        return value

    return jax.grad(scalar)(params)


def parameter_covector(
    system: MechanicalSystem,
    theta: ParamVector,
    q: Vector,
    *,
    products=(),
    rates=(),
    gravity=None,
    damping=(),
) -> ParamVector:
    """The gradient in the uncertain parameters ``theta`` of

        sum_{(x, y) in products} x^T M(q) y + sum_{(x, u, y) in rates} x^T M'[u] y
            + gravity^T rho(q) + sum_{(x, qdot, v) in damping} x^T D(q, qdot) v,

    ``M'[u]`` the derivative of ``M(q)`` along ``u``. Under A.4 the inputs (30) and
    Slotine-Li's reference torque are such sums contracted with a vector, so this is
    ``Delta^T ybar`` of (34) without a reverse pass where the system has an
    `inertia_covector` (the robots' chains); otherwise it is autodiff of ``M`` and ``V``
    (`inertia_covector_autodiff`).

    **Arguments:**

    - `system`: the `MechanicalSystem`; `theta`: the parameter values (the gradient does
      not depend on them under A.4); `q`: the configuration.
    - `products`, `rates`, `gravity`, `damping`: the terms above (tuples of vectors).

    **Returns:** the gradient, shape ``(m,)`` (columns of ``system.parameter_names``).
    """
    if not system.num_parameters:
        return jnp.zeros((0,), q.dtype)
    params = system.params(theta)
    hook = system.fast_paths.inertia_covector
    if hook is None:
        covector = inertia_covector_autodiff(system, q, products, rates, gravity, params)
    else:
        covector = hook(q, tuple(products), tuple(rates), gravity, params)
    total = jnp.stack([covector[n] for n in system.parameter_names]).astype(q.dtype)
    if damping:

        def friction(theta_):
            params_ = system.params(theta_)
            return sum(x @ system.damping(q, qdot, params_) @ v for x, qdot, v in damping)

        total = total + jax.grad(friction)(theta)
    return total
