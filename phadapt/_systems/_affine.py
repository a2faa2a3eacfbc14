"""Assumption A.4: M, D and rho affine in the uncertain parameters, eq. (25)."""

import math

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._compile import jit
from .._tracing import CALL_JAXPR_PARAM, BoundedCache
from ._system import MechanicalSystem
from ._validation import sample_points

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


#: Primitives whose outputs are, in the parameters, of the highest degree of their inputs
#: (linear maps, rearrangements, sums).
_KEEPS_DEGREE = frozenset(
    {
        "add",
        "add_any",
        "sub",
        "neg",
        "reshape",
        "broadcast_in_dim",
        "squeeze",
        "expand_dims",
        "transpose",
        "slice",
        "concatenate",
        "stack",
        "split",
        "unstack",
        "pad",
        "reduce_sum",
        "cumsum",
        "copy",
        "copy_p",
        "rev",
        "reduce_precision",
    }
)
_NONLINEAR = math.inf


def _degrees(jaxpr, degrees_in) -> list[float]:
    """The polynomial degree in the parameters of each output of `jaxpr` (an upper
    bound: ``inf`` for anything not provably a polynomial), given its inputs' degrees."""
    degree = {}

    def of(v):
        return 0 if isinstance(v, jex.core.Literal) else degree.get(v, 0)

    for v, d in zip(jaxpr.invars, degrees_in, strict=True):
        degree[v] = d
    for eqn in jaxpr.eqns:
        ins = [of(v) for v in eqn.invars]
        name = eqn.primitive.name
        if not any(ins):
            outs = [0] * len(eqn.outvars)
        elif name in CALL_JAXPR_PARAM:
            sub = eqn.params[CALL_JAXPR_PARAM[name]]
            outs = _degrees(getattr(sub, "jaxpr", sub), ins)
        elif name in _KEEPS_DEGREE:
            outs = [max(ins)] * len(eqn.outvars)
        elif name in ("mul", "dot_general"):
            outs = [sum(ins)]
        elif name == "div":
            outs = [ins[0] if ins[1] == 0 else _NONLINEAR]
        elif name == "integer_pow" and eqn.params["y"] >= 0:
            outs = [ins[0] * eqn.params["y"]]
        elif name == "square":
            outs = [2 * ins[0]]
        elif name == "select_n" and ins[0] == 0:
            outs = [max(ins[1:])]
        elif name in ("gather", "dynamic_slice") and not any(ins[1:]):
            outs = [ins[0]]
        elif name == "convert_element_type" and jnp.issubdtype(
            eqn.outvars[0].aval.dtype, jnp.inexact
        ):
            outs = [ins[0]]
        else:
            outs = [_NONLINEAR] * len(eqn.outvars)
        for v, d in zip(eqn.outvars, outs, strict=True):
            degree[v] = d
    return [of(v) for v in jaxpr.outvars]


def affine_by_structure(system: MechanicalSystem) -> bool:
    """Whether M, D and rho are affine in the uncertain parameters by the structure of
    their computation (assumption A.4, eq. (25)): traced once each, every operation on
    the parameters is followed as a polynomial degree (a sum keeps it, a product adds
    it, anything else of a parameter counts as not affine). True proves A.4 for every
    q and q'; False only means the structure does not show it."""
    k, m = system.dof, system.num_parameters
    vector = jax.ShapeDtypeStruct((k,), system.real.dtype)
    theta = jax.ShapeDtypeStruct((m,), system.real.dtype)
    terms = (
        lambda q, qdot, th: system.mass(q, th),
        lambda q, qdot, th: system.damping_matrix(q, qdot, th),
        lambda q, qdot, th: system.rho(q, th),
    )
    for term in terms:
        try:
            closed = jax.make_jaxpr(term)(vector, vector, theta)
            # q and q' of degree 0, the parameters of degree 1 (constants: 0)
            degrees = _degrees(closed.jaxpr, [0, 0, 1])
        except Exception:  # no proof: the numerical check runs, and reports any error
            return False
        if max(degrees, default=0) > 1:
            return False
    return True


def check_affine(system: MechanicalSystem, *, rtol: float = 1e-9) -> None:
    """Check assumption A.4: M, D and rho are affine in the uncertain parameters, eq. (25).

    First by the structure of the computation (`affine_by_structure`: every operation
    on the parameters followed as a polynomial degree, which proves A.4 for every q and
    q'); where that shows nothing, by the Hessian of each term with respect to the
    uncertain parameters at sample points (one jitted, vmapped function of
    forward-over-forward derivatives). Every adaptive law runs it when it is built.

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
    if not affine_by_structure(system):
        check_by_hessians(system, rtol=rtol)
    if key is not None:
        _PASSED[key] = True


def check_by_hessians(system: MechanicalSystem, *, rtol: float = 1e-9) -> None:
    """`check_affine`'s numerical check (its Hessians at sample points), whatever the
    structure shows; raises as `check_affine`."""
    m = system.num_parameters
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

    # Evaluated once: compiled for one evaluation.
    curvature = np.asarray(jit(jax.vmap(relative_curvature), one_shot=True)(qs, qdots))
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
