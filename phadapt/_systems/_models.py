"""Built-in models: the paper's 2R planar arm (Sec. IV), a vertical 2R arm, a k-link
planar chain and a pendulum, with the paper's parameter values (Table I)."""

import jax
import jax.numpy as jnp

from ._system import MechanicalSystem

PAPER_PARAMETERS = {"m1": (1.2, 1.0), "m2": (1.2, 1.0), "d1": (0.0, 1.0), "d2": (0.0, 1.0)}
"""Table I: ``{name: (nominal, real)}`` of the uncertain parameters m1, m2, d1, d2."""
PAPER_CONSTANTS = {"l1": 1.0, "r1": 1.0, "r2": 1.0, "I1": 1.0, "I2": 1.0}
"""The link constants of Sec. IV: l1 = r1 = r2 = I1 = I2 = 1."""


def _built_in(functions, dof, uncertain, constants, defaults) -> MechanicalSystem:
    """A built-in model: its `functions` (``mass_matrix``, ``potential``, ``damping``), the
    `uncertain` parameters (default: the first of `defaults`) and the `constants` over
    the second of `defaults`.

    The functions are module-level, not lambdas: two calls give equal static fields, so
    what was compiled for one model serves the next."""
    default_uncertain, default_constants = defaults
    return MechanicalSystem(
        dof=dof,
        uncertain=default_uncertain if uncertain is None else uncertain,
        constants={**default_constants, **(constants or {})},
        **functions,
    )


def planar_2r_mass_matrix(q, params):
    """M(q) of the 2R planar arm, eq. (41)."""
    m1, m2 = params["m1"], params["m2"]
    l1, r1, r2, i1, i2 = (params[n] for n in ("l1", "r1", "r2", "I1", "I2"))
    a1 = m1 * r1**2 + m2 * l1**2 + i1
    a2 = m2 * r2**2 + i2
    b = m2 * l1 * r2
    c2 = jnp.cos(q[1])
    return jnp.stack(
        [
            jnp.stack([a1 + a2 + 2 * b * c2, a2 + b * c2]),
            jnp.stack([a2 + b * c2, a2 + 0 * c2]),
        ]
    )


def planar_2r_damping(q, qdot, params):
    """D = diag(d1, d2): viscous joint friction."""
    del qdot
    return jnp.diag(jnp.stack([params["d1"], params["d2"]])).astype(q.dtype)


_PLANAR_2R = {"mass_matrix": planar_2r_mass_matrix, "damping": planar_2r_damping}


def planar_2r(uncertain=None, constants=None) -> MechanicalSystem:
    """The paper's 2R planar manipulator in the horizontal plane (Sec. IV, eq. (41), no
    gravity), with ``D = diag(d1, d2)``.

    **Arguments:**

    - `uncertain`: ``{name: (nominal, real)}``; default ``m1, m2, d1, d2`` of Table I
      (nominal 1.2, 1.2, 0, 0; real 1, 1, 1, 1).
    - `constants`: the link constants ``l1, r1, r2, I1, I2``, default one each.

    **Returns:** a `MechanicalSystem` with ``dof = 2``.
    """
    return _built_in(_PLANAR_2R, 2, uncertain, constants, (PAPER_PARAMETERS, PAPER_CONSTANTS))


#: Standard gravity [m/s^2], the default ``g`` of the models with gravity.
GRAVITY = 9.81


def vertical_2r_potential(q, params):
    """V(q) of the 2R arm in a vertical plane, angles from the horizontal::

        V = g [m1 r1 sin q1 + m2 (l1 sin q1 + r2 sin(q1 + q2))],

    affine in the masses, so ``rho = dV/dq`` satisfies assumption A.4, eq. (25).
    """
    m1, m2, g = params["m1"], params["m2"], params["g"]
    l1, r1, r2 = params["l1"], params["r1"], params["r2"]
    s1, s12 = jnp.sin(q[0]), jnp.sin(q[0] + q[1])
    return g * (m1 * r1 * s1 + m2 * (l1 * s1 + r2 * s12))


_VERTICAL_2R = {**_PLANAR_2R, "potential": vertical_2r_potential}


def vertical_2r(uncertain=None, constants=None) -> MechanicalSystem:
    """The paper's 2R arm (41) turned into a vertical plane: gravity ``g`` along ``-y``.

    ``M(q)`` and ``D`` are those of `planar_2r`; ``q = 0`` is the arm stretched out
    horizontally, and ``rho = dV/dq`` is affine in the masses (A.4 holds).

    **Arguments:**

    - `uncertain`: default ``m1, m2, d1, d2`` of Table I.
    - `constants`: default ``l1, r1, r2, I1, I2`` one each and ``g = 9.81``.

    **Returns:** a `MechanicalSystem` with ``dof = 2``.
    """
    defaults = (PAPER_PARAMETERS, {**PAPER_CONSTANTS, "g": GRAVITY})
    return _built_in(_VERTICAL_2R, 2, uncertain, constants, defaults)


def _chain_centres(q, params):
    """Centres of mass ``(x_i, y_i)`` of a planar chain, relative joint angles ``q``::

        phi_i = q_1 + ... + q_i,   c_i = sum_{j<i} l_j e(phi_j) + r_i e(phi_i),

    ``e(phi) = (cos phi, sin phi)``. Returns an array of shape ``(k, 2)``.
    """
    k = q.shape[0]
    phi = jnp.cumsum(q)
    e = jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=1)
    lengths = jnp.stack([params[f"l{j + 1}"] for j in range(k - 1)] + [0.0 * q[0]])
    joints = jnp.cumsum(lengths[:, None] * e, axis=0) - lengths[:, None] * e  # joint i origin
    radii = jnp.stack([params[f"r{i + 1}"] for i in range(k)])
    return joints + radii[:, None] * e


def planar_chain_mass_matrix(q, params):
    """M(q) of a k-link planar chain, built from the link Jacobians::

        M(q) = sum_i  m_i J_i(q)^T J_i(q) + I_i w_i w_i^T,

    ``J_i = d c_i / dq`` (by autodiff of `_chain_centres`) and ``w_i = (1,..,1,0,..,0)``
    (``i`` ones: link ``i`` turns at ``q_1' + .. + q_i'``). Affine in ``m_i`` and ``I_i``.
    At k = 2 it is eq. (41) exactly.
    """
    k = q.shape[0]
    jac = jax.jacfwd(_chain_centres)(q, params)  # (k, 2, k)
    masses = jnp.stack([params[f"m{i + 1}"] for i in range(k)])
    inertias = jnp.stack([params[f"I{i + 1}"] for i in range(k)])
    translational = jnp.einsum("i,iaj,ial->jl", masses, jac, jac)
    w = jnp.tril(jnp.ones((k, k), q.dtype))  # row i: w_i
    return translational + (w.T * inertias) @ w


def planar_chain_potential(q, params):
    """``V = g sum_i m_i y_i(q)``: gravity along ``-y`` (zero for ``g = 0``)."""
    k = q.shape[0]
    masses = jnp.stack([params[f"m{i + 1}"] for i in range(k)])
    return params["g"] * masses @ _chain_centres(q, params)[:, 1]


def planar_chain_damping(q, qdot, params):
    """D = diag(d_1, ..., d_k): viscous joint friction."""
    del qdot
    k = q.shape[0]
    return jnp.diag(jnp.stack([params[f"d{i + 1}"] for i in range(k)])).astype(q.dtype)


_PLANAR_CHAIN = {
    "mass_matrix": planar_chain_mass_matrix,
    "potential": planar_chain_potential,
    "damping": planar_chain_damping,
}


def chain_parameters(k: int, uncertain=None, constants=None, gravity: float = 0.0):
    """``(uncertain, constants)`` of a k-link planar chain (`phadapt.planar_chain`): the
    defaults filled in and every link's values checked to be there.

    **Raises:** `ValueError` if `k` is not a positive int or a link constant is missing.
    """
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"`k` must be a positive int (number of links), got {k!r}.")
    if uncertain is None:
        uncertain = {f"m{i + 1}": (1.2, 1.0) for i in range(k)}
        uncertain |= {f"d{i + 1}": (0.0, 1.0) for i in range(k)}
    defaults = {f"l{i + 1}": 1.0 for i in range(k - 1)}
    defaults |= {f"r{i + 1}": 1.0 for i in range(k)} | {f"I{i + 1}": 1.0 for i in range(k)}
    defaults["g"] = gravity
    defaults = {n: v for n, v in defaults.items() if n not in uncertain}
    constants = {**defaults, **(constants or {})}
    known = {**constants, **uncertain}
    missing = [
        f"{n}{i + 1}" for n in ("m", "d") for i in range(k) if f"{n}{i + 1}" not in known
    ]
    if missing:
        raise ValueError(
            f"planar_chain({k}) needs values for {missing} (constant or uncertain)."
        )
    return uncertain, constants


def planar_chain_autodiff(k: int, uncertain=None, constants=None, gravity: float = 0.0):
    """`phadapt.planar_chain` on the generic path: ``M(q)`` from the link Jacobians by
    autodiff and every derivative of it by autodiff (no `RobotDynamics`), the reference
    the recursive chain is checked against; the same arguments."""
    uncertain, constants = chain_parameters(k, uncertain, constants, gravity)
    return MechanicalSystem(dof=k, uncertain=uncertain, constants=constants, **_PLANAR_CHAIN)


PENDULUM_PARAMETERS = {"m": (0.8, 1.0), "c": (0.0, 0.3)}
PENDULUM_CONSTANTS = {"l": 0.5, "g": GRAVITY}


def pendulum_mass_matrix(q, params):
    return jnp.reshape(params["m"] * params["l"] ** 2, (1, 1)) + 0 * q[0]


def pendulum_potential(q, params):
    return params["m"] * params["g"] * params["l"] * (1 - jnp.cos(q[0]))


def pendulum_damping(q, qdot, params):
    return jnp.reshape(params["c"], (1, 1)) + 0 * q[0]


_PENDULUM = {
    "mass_matrix": pendulum_mass_matrix,
    "potential": pendulum_potential,
    "damping": pendulum_damping,
}


def pendulum(uncertain=None, constants=None) -> MechanicalSystem:
    """A 1-DOF pendulum: point mass ``m`` on a massless rod ``l``, viscous friction ``c``::

        M = m l^2,   V = m g l (1 - cos q),   D = c      (q = 0 hanging down).

    **Arguments:**

    - `uncertain`: ``{name: (nominal, real)}``; default ``m`` (nominal 0.8, real 1) and
      ``c`` (nominal 0, real 0.3).
    - `constants`: default ``l = 0.5``, ``g = 9.81``.

    **Returns:** a `MechanicalSystem` with ``dof = 1``.
    """
    defaults = (PENDULUM_PARAMETERS, PENDULUM_CONSTANTS)
    return _built_in(_PENDULUM, 1, uncertain, constants, defaults)
