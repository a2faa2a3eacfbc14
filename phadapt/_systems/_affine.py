"""Assumption A.4: M, D and rho affine in the uncertain parameters, eq. (25)."""

import jax
import jax.numpy as jnp
import numpy as np

from ._system import MechanicalSystem, sample_points


def check_affine(system: MechanicalSystem, *, rtol: float = 1e-9) -> None:
    """Check assumption A.4: M, D and rho are affine in the uncertain parameters, eq. (25).

    Evaluates the Hessian of each term with respect to the uncertain parameters at
    sample points; a non-zero entry names the term and the parameter.

    **Raises** `ValueError` naming the offending term and parameter.
    """
    if system.num_parameters == 0:
        return
    qs, qdots = sample_points(system, seed=1)
    terms = {
        "mass_matrix M(q)": lambda q, qdot, th: system.mass(q, th),
        "damping D(q, q')": lambda q, qdot, th: system.damping_matrix(q, qdot, th),
        "potential gradient rho(q) = dV/dq": lambda q, qdot, th: system.rho(q, th),
    }
    # Evaluate at the midpoint of nominal and real, away from special values like zero.
    theta = 0.5 * (system.nominal + system.real) + 0.1
    for label, term in terms.items():
        for q, qdot in zip(qs, qdots, strict=True):
            value = term(q, qdot, theta)
            hess = jax.hessian(lambda th, q=q, qdot=qdot, term=term: term(q, qdot, th))(theta)
            hess = jnp.abs(hess).reshape(-1, system.num_parameters, system.num_parameters)
            per_param = jnp.max(hess, axis=(0, 2))
            scale = float(jnp.max(jnp.abs(value))) + 1.0
            bad = [
                name
                for name, h in zip(system.parameter_names, per_param, strict=True)
                if float(h) > rtol * scale
            ]
            if bad:
                raise ValueError(
                    f"Assumption A.4 fails: the {label} is not affine in the uncertain "
                    f"parameter(s) {bad} (second derivative up to {float(max(per_param)):.3g}"
                    f" at q={np.asarray(q).round(3)}). The adaptive law (33)-(34) needs "
                    "M, D and rho affine in the uncertain parameters: make those "
                    "parameters constants, or reparameterize (e.g. use a lumped inertia "
                    "such as a1 = m1 r1^2 + m2 l1^2 + I1 as the uncertain parameter)."
                )
