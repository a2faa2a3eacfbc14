"""The eager checks of a new `MechanicalSystem` (tier one of the errors: shapes, finiteness,
symmetry and definiteness at sample points, and the written-out fast paths against central
differences of the system's own ``M`` and ``V``), run once when it is built with concrete
values. Each failure is a `ValueError` that says what to change."""

import concurrent.futures
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._compile import jit, one_shot_functions
from ._linalg import quadratic


def sample_points(system, n: int = 6, seed: int = 0):
    """`n` seeded configurations (the first at zero) and velocities where the checks look."""
    rng = np.random.default_rng(seed)
    k = system.dof
    qs = rng.uniform(-np.pi, np.pi, size=(n, k))
    qs[0] = 0.0
    qdots = rng.normal(size=(n, k))
    return jnp.asarray(qs), jnp.asarray(qdots)


def _model_terms(system, qs, qdots) -> dict:
    """``M``, ``D`` and ``V`` (and the mass action, where given) of the user's functions
    at the sample points, for the nominal and the real parameters (leading axes: point,
    then nominal/real), as NumPy arrays. One compiled program: called eagerly, every
    operation of the user's functions would compile on its own."""
    return jax.tree.map(np.asarray, _model_terms_jit(system, qs, qdots))


@functools.partial(jit, one_shot=True)  # checked once: compiled for one evaluation
def _model_terms_jit(system, qs, qdots):
    def at(q, qdot, theta):
        params = system.params(theta)
        terms = {
            "mass": system.mass_matrix(q, params),
            "damping": system.damping(q, qdot, params),
            "potential": system.potential(q, params),
        }
        if system.fast_paths.mass_action is not None:
            terms["action"] = system.fast_paths.mass_action(q, qdot, params)
        return terms

    thetas = jnp.stack([system.nominal, system.real])
    per_point = jax.vmap(at, in_axes=(None, None, 0))
    return jax.vmap(per_point, in_axes=(0, 0, None))(qs, qdots, thetas)


def validate(system) -> None:
    """Every eager check of `system` (a `MechanicalSystem` with concrete values); raises
    `ValueError` on the first failure."""
    k = system.dof
    for label, theta in (("nominal", system.nominal), ("real", system.real)):
        if not np.all(np.isfinite(np.asarray(theta))):
            raise ValueError(f"The {label} parameter values contain NaN or inf: {theta}.")
    for name, value in system.constants.items():
        if not np.all(np.isfinite(np.asarray(value))):
            raise ValueError(f"The constant `{name}` is NaN or inf: {value}.")
    qs, qdots = sample_points(system)
    terms = _model_terms(system, qs, qdots)
    points = np.asarray(qs)
    for name, key, shape, what in (
        ("mass_matrix", "mass", (k, k), f"a ({k}, {k}) array"),
        ("damping", "damping", (k, k), f"a ({k}, {k}) array"),
        ("potential", "potential", (), "a scalar"),
        ("mass_action(q, v, params)", "action", (k,), f"shape ({k},)"),
    ):
        if key not in terms:
            continue
        values = terms[key]
        if values.shape[2:] != shape:
            raise ValueError(
                f"`{name}` must return {what} for dof={k}, got shape {values.shape[2:]}."
            )
        finite = np.isfinite(values.reshape(*values.shape[:2], -1)).all(axis=2)
        if not finite.all():
            i, j = np.argwhere(~finite)[0]
            raise ValueError(
                f"`{name}` returns NaN or inf at q={points[i].round(3)} with the "
                f"{('nominal', 'real')[j]} parameters."
            )
    for i, (q, qdot) in enumerate(zip(points, np.asarray(qdots), strict=True)):
        for j, label in enumerate(("nominal", "real")):
            mass = terms["mass"][i, j]
            scale = float(np.max(np.abs(mass))) + 1e-300
            if float(np.max(np.abs(mass - mass.T))) > 1e-10 * scale:
                raise ValueError(
                    f"`mass_matrix` is not symmetric at q={q.round(3)} with the "
                    f"{label} parameters."
                )
            smallest = float(np.linalg.eigvalsh(mass)[0])
            if not smallest > 1e-12 * scale:
                # A positive eigenvalue this far below the largest entry is lost in the
                # rounding of the others: say so, not "not positive definite".
                what = (
                    f"is numerically singular (smallest eigenvalue {smallest:.3g}, below "
                    f"1e-12 of its largest entry {scale:.3g})"
                    if smallest > 0
                    else f"is not positive definite (smallest eigenvalue {smallest:.3g})"
                )
                raise ValueError(
                    f"`mass_matrix` {what} at q={q.round(3)} with the {label} "
                    "parameters. Check the parameter values and the formula."
                )
            damping = terms["damping"][i, j]
            sym = 0.5 * (damping + damping.T)
            dscale = float(np.max(np.abs(sym))) + 1.0
            if float(np.linalg.eigvalsh(sym)[0]) < -1e-10 * dscale:
                raise ValueError(
                    f"`damping` is not positive semidefinite at q={q.round(3)} "
                    f"with the {label} parameters: it would inject energy."
                )
            if "action" in terms:
                action = terms["action"][i, j]
                if float(np.max(np.abs(action - mass @ qdot))) > 1e-10 * scale * (
                    1.0 + float(np.max(np.abs(qdot)))
                ):
                    raise ValueError(
                        f"`mass_action(q, v, params)` must equal `mass_matrix(q, params) @ v` "
                        f"(shape ({k},)); it differs at q={q.round(3)} with the "
                        f"{label} parameters."
                    )
    checks = []
    if system.fast_paths.mass_form_gradient is not None:
        checks.append(_validate_form_gradient)
    if system.fast_paths.inertia_covector is not None and system.num_parameters:
        checks.append(_validate_covector)
    if system.fast_paths.inertial_torque is not None:
        checks.append(_validate_inertial_torque)
    # Each check compiles its function (slow for a robot arm), and XLA
    # compiles without the GIL: side by side on the cores. The first failure is raised.
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(checks))) as pool:
        # Each calls the system's compiled functions once: compiled for one evaluation.
        once = one_shot_functions(system)
        futures = [pool.submit(check, once, qs[1], qdots) for check in checks]
    for future in futures:
        future.result()


#: Central-difference step (relative to ``1 + |q|``) of the checks of the written-out
#: derivatives: they use the system's own compiled ``M`` and ``V`` (a wrong formula is off
#: by O(1); the differences are good to ~1e-9).
_DIFFERENCE_STEP = 1e-5
_DIFFERENCE_RTOL = 1e-6
#: The differences' rounding error, in units of ``eps |f| / h`` (``|f|``: the magnitude of
#: the terms differenced): a derivative that is truly zero is computed as this rounding,
#: which a tolerance relative to the derivative alone would refuse. 1e3 covers the few
#: roundings of each term; a wrong formula is still off by O(|f|), 1e7 times more.
_ROUNDING_FACTOR = 1e3


def _step(q) -> float:
    return _DIFFERENCE_STEP * (1.0 + float(jnp.max(jnp.abs(q))))


def _central_difference(fn, q, direction):
    h = _step(q)
    return (fn(q + h * direction) - fn(q - h * direction)) / (2.0 * h)


def _rounding(q, *magnitudes) -> float:
    """The rounding error of central differences, at `q`, of terms whose magnitudes are
    `magnitudes` (e.g. ``|x| |M| |y|`` for a form)."""
    return _ROUNDING_FACTOR * float(np.finfo(float).eps) * sum(magnitudes) / _step(q)


def _size(vector) -> float:
    return float(np.sum(np.abs(np.asarray(vector, float))))


def _check_close(given, expected, label: str, q, rounding: float) -> None:
    """Refuse `given` unless it equals `expected` (central differences) to their
    truncation (relative) and their `rounding` (absolute, from `_rounding`)."""
    given, expected = np.asarray(given, float), np.asarray(expected, float)
    tolerance = _DIFFERENCE_RTOL * float(np.max(np.abs(expected))) + rounding + 1e-300
    if given.shape != expected.shape or not (
        float(np.max(np.abs(given - expected))) <= tolerance
    ):
        raise ValueError(f"{label}; it differs at q={np.asarray(q).round(3)}.")


def _validate_form_gradient(system, q, vectors) -> None:
    """The system's `mass_form_gradient` against central differences of its own
    `mass_matrix` at one configuration, for distinct and for equal vectors."""
    params = system.params(system.real)
    x, y = vectors[:2]
    eye = np.eye(system.dof)

    def mass_at(q_):
        return np.asarray(system.mass_matrix(q_, params), float)

    slopes = [_central_difference(mass_at, q, jnp.asarray(e)) for e in eye]
    mass = float(np.max(np.abs(mass_at(q))))
    for a, b in ((x, y), (x, x)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        _check_close(
            system.fast_paths.mass_form_gradient(q, a, b, params),
            [a @ slope @ b for slope in slopes],
            "`mass_form_gradient(q, x, y, params)` must equal d/dq (x^T M(q) y)",
            q,
            _rounding(q, _size(a) * mass * _size(b)),
        )


def _validate_covector(system, q, vectors) -> None:
    """The system's `inertia_covector` against its own `mass_matrix` and `potential` at
    one configuration, every kind of term at once: the scalar is affine in each uncertain
    parameter, so a unit step in it gives its gradient exactly, and the ``M'`` and
    ``rho`` terms are central differences in ``q``."""
    x, y, u, w, g = vectors[:5]

    def scalar(theta):
        """The scalar at `theta`, and the magnitude of its terms (times the step ``h``:
        the ``M'`` and ``rho`` terms are differences, the first term is not)."""
        params = system.params(theta)

        def form(q_, a, b):
            return float(quadratic(a, system.mass_matrix(q_, params), b))

        def energy(q_):
            return float(system.potential(q_, params))

        mass = float(np.max(np.abs(np.asarray(system.mass_matrix(q, params)))))
        magnitude = _step(q) * _size(x) * mass * _size(y) + (
            _size(w) * mass * _size(y) + abs(energy(q)) * _size(g)
        )
        value = (
            form(q, x, y)
            + _central_difference(lambda r: form(r, w, y), q, u)
            + _central_difference(energy, q, g)
        )
        return value, magnitude

    theta = system.real
    base, base_magnitude = scalar(theta)
    stepped = [scalar(theta.at[j].add(1.0)) for j in range(system.num_parameters)]
    expected = [value - base for value, _ in stepped]
    magnitude = base_magnitude + max(m for _, m in stepped)
    params = system.params(theta)
    given = system.fast_paths.inertia_covector(q, ((x, y),), ((w, u, y),), g, params)
    _check_close(
        [given[n] for n in system.parameter_names],
        expected,
        "`inertia_covector` must equal the gradient in params of "
        "x^T M y + x^T M'[u] y + g^T rho (of `mass_matrix` and `potential`)",
        q,
        _rounding(q, magnitude),
    )


def _validate_inertial_torque(system, q, vectors) -> None:
    """The system's `inertial_torque` against its own `mass_matrix` and `potential` at one
    configuration: ``M a`` exactly, ``M'[u] w``, ``d/dq (u^T M u)`` and ``rho`` by central
    differences in ``q``."""
    a, u, w = vectors[:3]
    params = system.params(system.real)

    def mass_at(q_):
        return np.asarray(system.mass_matrix(q_, params), float)

    def energy(q_):
        return float(system.potential(q_, params))

    eye = np.eye(system.dof)
    kinetic_gradient = [
        _central_difference(lambda r: float(u @ mass_at(r) @ u), q, jnp.asarray(e)) for e in eye
    ]
    rho = [_central_difference(energy, q, jnp.asarray(e)) for e in eye]
    expected = (
        mass_at(q) @ np.asarray(a)
        + _central_difference(mass_at, q, u) @ np.asarray(w)
        - 0.5 * np.asarray(kinetic_gradient)
        + np.asarray(rho)
    )
    mass = float(np.max(np.abs(mass_at(q))))
    magnitude = _step(q) * mass * _size(a) + (
        mass * _size(u) * _size(w) + mass * _size(u) ** 2 + abs(energy(q))
    )
    _check_close(
        system.fast_paths.inertial_torque(q, a, u, w, params),
        expected,
        "`inertial_torque(q, a, u, w, params)` must equal M a + M'[u] w - 1/2 d/dq "
        "(u^T M u) + rho (of `mass_matrix` and `potential`)",
        q,
        _rounding(q, magnitude),
    )
