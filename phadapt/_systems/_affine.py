"""Assumption A.4: M, D and rho affine in the uncertain parameters, eq. (25)."""

import jax
import jax.numpy as jnp
import numpy as np

from .._misc import BoundedCache, is_concrete, jit, one_shot_compiles
from ._system import MechanicalSystem, sample_points

_TERMS = ("mass_matrix M(q)", "damping D(q, q')", "potential gradient rho(q) = dV/dq")

#: Systems that passed, so that every law built for one system checks it once.
_PASSED = BoundedCache(64)


def _system_key(system: MechanicalSystem, rtol: float):
    """The system's functions and static fields with the bytes of its arrays, or None."""
    leaves, treedef = jax.tree.flatten(system)
    try:
        key = (treedef, tuple(np.asarray(leaf).tobytes() for leaf in leaves), float(rtol))
        hash(key)
    except (
        TypeError,
        jax.errors.ConcretizationTypeError,
        jax.errors.TracerArrayConversionError,
    ):
        return None
    return key


def check_affine(system: MechanicalSystem, *, rtol: float = 1e-9) -> None:
    """Check assumption A.4: M, D and rho are affine in the uncertain parameters, eq. (25).

    Evaluates the Hessian of each term with respect to the uncertain parameters at sample
    points (one jitted, vmapped function of forward-over-forward derivatives, so a robot
    with dozens of parameters is checked in seconds). Every adaptive law runs it when it
    is built.

    **Arguments:**

    - `system`: the `MechanicalSystem` to check.
    - `rtol`: a Hessian entry above ``rtol * (max |term| + 1)`` counts as curvature.

    **Returns:** `None` when A.4 holds.

    **Raises:** `ValueError` naming the offending term (``M``, ``D`` or ``rho``) and
    parameter(s), with a hint to make them constants or reparameterize.
    """
    m = system.num_parameters
    if m == 0:
        return
    key = _system_key(system, rtol)
    if key is not None and key in _PASSED:
        return
    qs, qdots = sample_points(system, seed=1)
    # Evaluate at the midpoint of nominal and real, away from special values like zero
    # (in NumPy where concrete: no program compiled for it).
    nominal, real = system.nominal, system.real
    if is_concrete(nominal, real):
        nominal, real = np.asarray(nominal), np.asarray(real)
    theta = 0.5 * (nominal + real) + 0.1
    terms = (
        lambda q, qdot, th: system.mass(q, th),
        lambda q, qdot, th: system.damping_matrix(q, qdot, th),
        lambda q, qdot, th: system.rho(q, th),
    )

    def relative_curvature(q, qdot):
        rows = []
        for term in terms:

            def of_theta(th, term=term):
                return term(q, qdot, th)

            scale = jnp.max(jnp.abs(of_theta(theta))) + 1.0
            hess = jnp.abs(jax.jacfwd(jax.jacfwd(of_theta))(theta)).reshape(-1, m, m)
            rows.append(jnp.max(hess, axis=(0, 2)) / scale)
        return jnp.stack(rows)  # (terms, m)

    with one_shot_compiles():  # evaluated once: compiled for one evaluation
        curvature = np.asarray(jit(jax.vmap(relative_curvature))(qs, qdots))
    for t, label in enumerate(_TERMS):
        for s in range(qs.shape[0]):
            row = curvature[s, t]
            bad = [n for n, c in zip(system.parameter_names, row, strict=True) if c > rtol]
            if bad:
                raise ValueError(
                    f"Assumption A.4 fails: the {label} is not affine in the uncertain "
                    f"parameter(s) {bad} (relative second derivative up to {row.max():.3g}"
                    f" at q={np.asarray(qs[s]).round(3)}). The adaptive law (33)-(34) needs "
                    "M, D and rho affine in the uncertain parameters: make those "
                    "parameters constants, or reparameterize (e.g. use a lumped inertia "
                    "such as a1 = m1 r1^2 + m2 l1^2 + I1 as the uncertain parameter)."
                )
    if key is not None:
        _PASSED[key] = True
