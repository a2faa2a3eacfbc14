"""Fully actuated port-Hamiltonian mechanical systems, eq. (12)-(13)."""

import concurrent.futures
import functools
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._compile import jit, one_shot_functions
from .._custom_types import (
    DampingFn,
    InertiaCovectorFn,
    InertialTorqueFn,
    MassActionFn,
    MassFormGradientFn,
    MassMatrixFn,
    Matrix,
    Params,
    ParamVector,
    PotentialFn,
    Scalar,
    Vector,
)
from ._linalg import matvec, quadratic, solve_spd


def _zero_potential(q, params):
    del params
    return jnp.zeros((), q.dtype)


def _zero_damping(q, qdot, params):
    del qdot, params
    return jnp.zeros((q.shape[0], q.shape[0]), q.dtype)


class MechanicalSystem(eqx.Module):
    """A fully actuated PH mechanical system with uncertain parameters, eq. (12)-(13).

    The Hamiltonian is ``H(q, p) = 1/2 p^T M(q)^{-1} p + V(q)`` and the dynamics are
    eq. (12)-(13) with ``G = I``::

        q' = dH/dp,   p' = -dH/dq - D(q, q') dH/dp + u,   y = dH/dp = q'.

    The user supplies plain JAX functions; every derivative comes from autodiff.

    **Main arguments:**

    - `mass_matrix`: ``M(q, params) -> (k, k)``, symmetric positive definite.
    - `dof`: the number of joints ``k``.
    - `uncertain`: ``{name: (nominal, real)}`` for each uncertain parameter ``z_i`` of
      assumption A.4, eq. (25). The controller only knows the nominal values; the plant
      uses the real ones. Order is kept: it is the column order of the regressor ``Delta``.

    **Other arguments:**

    - `constants`: ``{name: value}`` for the known parameters.
    - `potential`: ``V(q, params) -> ()``; zero if omitted (so ``rho = dV/dq = 0``).
    - `damping`: ``D(q, q', params) -> (k, k)``, positive semidefinite; zero if omitted.
    - `mass_action`: ``(q, v, params) -> M(q) v``, optional, equal to
      ``mass_matrix(q, params) @ v``: a recursion that never forms ``M`` (the robots'
      `phadapt.robots` chains, Featherstone Sec. 5.3). Where given, the products of ``M``,
      ``M'[v]`` and ``d/dq (v^T M v)`` with vectors that the plant and the laws need
      (`hamiltonian_gradient_q`, `tracking_input`, `coriolis`) differentiate it instead of
      ``M``, in ``O(k)`` rather than through a ``k x k`` matrix; omitted, they use
      `mass_matrix` (bit for bit as before).
    - `mass_form_gradient`: ``(q, x, y, params) -> d/dq (x^T M(q) y)``, optional, written
      out (the robots' chains: one motion cross product per joint). Where given, the
      plant's ``dH/dq`` and the kinetic-energy gradients of (30) and `coriolis` come from
      it rather than from a reverse pass through `mass_action` or `mass_matrix`; it is
      checked against central differences of `mass_matrix` when the system is built.
    - `inertia_covector`: ``(q, products, rates, gravity, params) -> Params``, optional:
      the gradient in ``params`` (a dict like ``params``) of the scalar
      ``sum_{(x, y) in products} x^T M(q) y + sum_{(x, u, y) in rates} x^T M'[u] y +
      gravity^T rho(q)`` (``gravity`` a vector or ``None``), written out rather than
      autodiff's reverse pass. Where given, the adaptive laws take ``Delta^T ybar`` of
      (34) (and Slotine-Li's ``Y^T s``) from it (`parameter_covector`); the robots'
      chains write it as one product per body. Checked against `mass_matrix` and
      `potential` (unit steps in the parameters, central differences in ``q``) at one
      configuration when the system is built.
    - `inertial_torque`: ``(q, a, u, w, params) -> M(q) a + M'[u] w - 1/2 d/dq (u^T M(q) u)
      + rho(q)``, optional: the model terms of the tracking input (30) (``a = q_d''``,
      ``u = q_d'``, ``w = (q_d' + y)/2``) as one recursion (the robots' chains), instead
      of `mass_action`, its derivative, `mass_form_gradient` and ``rho`` one by one.
      Checked against central differences of `mass_matrix` and `potential` when the
      system is built.

    ``params`` handed to the functions is a dict holding both the constants and the
    uncertain parameters (nominal, estimated or real, depending on who calls).

    **Raises:** `ValueError` (at construction, with concrete values) for a function of the
    wrong shape (or not a function), a mass matrix that is not symmetric positive definite
    or damping that is not positive semidefinite at sample points, a name both constant
    and uncertain, `uncertain` or `constants` that are not mappings, an uncertain value
    that is not a pair of numbers, or NaN parameter values; the message says what to
    change.
    """

    mass_matrix: MassMatrixFn = eqx.field(static=True)
    potential: PotentialFn = eqx.field(static=True)
    damping: DampingFn = eqx.field(static=True)
    mass_action: MassActionFn | None = eqx.field(static=True)
    mass_form_gradient: MassFormGradientFn | None = eqx.field(static=True)
    inertia_covector: InertiaCovectorFn | None = eqx.field(static=True)
    inertial_torque: InertialTorqueFn | None = eqx.field(static=True)
    dof: int = eqx.field(static=True)
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    nominal: ParamVector
    real: ParamVector
    constants: dict[str, Scalar]

    def __init__(
        self,
        mass_matrix: MassMatrixFn,
        dof: int,
        uncertain: Mapping[str, tuple[float, float]],
        constants: Mapping[str, float] | None = None,
        potential: PotentialFn | None = None,
        damping: DampingFn | None = None,
        mass_action: MassActionFn | None = None,
        mass_form_gradient: MassFormGradientFn | None = None,
        inertia_covector: InertiaCovectorFn | None = None,
        inertial_torque: InertialTorqueFn | None = None,
    ):
        if not callable(mass_matrix):
            raise ValueError("`mass_matrix` must be a function M(q, params) -> (k, k).")
        if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
            raise ValueError(f"`dof` must be a positive int, got {dof!r}.")
        for name, value in (("uncertain", uncertain), ("constants", constants)):
            if value is not None and not isinstance(value, Mapping):
                raise ValueError(
                    f"`{name}` must be a mapping {{name: ...}}, got {type(value).__name__}."
                )
        constants = dict(constants or {})
        uncertain = dict(uncertain)
        clash = set(constants) & set(uncertain)
        if clash:
            raise ValueError(f"Parameters {sorted(clash)} are both constant and uncertain.")
        for name, pair in uncertain.items():
            if not (isinstance(pair, tuple | list) and len(pair) == 2):
                raise ValueError(
                    f"`uncertain[{name!r}]` must be a (nominal, real) pair, got {pair!r}."
                )
            if np.ndim(pair[0]) or np.ndim(pair[1]):
                raise ValueError(
                    f"`uncertain[{name!r}]` must be a pair of numbers (one parameter), got "
                    f"{pair!r}; give each component its own name."
                )
        for name, fn, signature in (
            ("potential", potential, "V(q, params) -> ()"),
            ("damping", damping, "D(q, q', params) -> (k, k)"),
        ):
            if fn is not None and not callable(fn):
                raise ValueError(
                    f"`{name}` must be a function {signature}, got {type(fn).__name__}."
                )
        self.mass_matrix = mass_matrix
        self.potential = _zero_potential if potential is None else potential
        self.damping = _zero_damping if damping is None else damping
        if mass_action is not None and not callable(mass_action):
            raise ValueError("`mass_action` must be a function (q, v, params) -> M(q) v.")
        self.mass_action = mass_action
        if mass_form_gradient is not None and not callable(mass_form_gradient):
            raise ValueError(
                "`mass_form_gradient` must be a function (q, x, y, params) -> d/dq (x^T M y)."
            )
        self.mass_form_gradient = mass_form_gradient
        if inertia_covector is not None and not callable(inertia_covector):
            raise ValueError(
                "`inertia_covector` must be a function (q, products, rates, gravity, params)."
            )
        self.inertia_covector = inertia_covector
        if inertial_torque is not None and not callable(inertial_torque):
            raise ValueError(
                "`inertial_torque` must be a function (q, a, u, w, params) -> (k,)."
            )
        self.inertial_torque = inertial_torque
        self.dof = dof
        self.parameter_names = tuple(uncertain)
        dtype = jnp.result_type(float)
        try:
            self.nominal = jnp.asarray([v[0] for v in uncertain.values()], dtype).reshape(-1)
            self.real = jnp.asarray([v[1] for v in uncertain.values()], dtype).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(
                f"`uncertain` values must be (nominal, real) pairs of numbers, got {uncertain}."
            ) from None
        try:
            self.constants = {k: jnp.asarray(v, dtype) for k, v in constants.items()}
        except (TypeError, ValueError):
            raise ValueError(f"`constants` values must be numbers, got {constants}.") from None
        if is_concrete(self.nominal, self.real, self.constants):
            _validate(self)

    # -- parameters -----------------------------------------------------------------
    @property
    def num_parameters(self) -> int:
        return len(self.parameter_names)

    def params(self, theta: ParamVector) -> Params:
        """The dict handed to the user's functions, with uncertain values ``theta``."""
        named = {n: theta[i] for i, n in enumerate(self.parameter_names)}
        return {**self.constants, **named}

    @property
    def parameter_error(self) -> ParamVector:
        """``z = real - nominal``: what the adaptive law must learn, eq. (25)."""
        return self.real - self.nominal

    def with_real(self, real: ParamVector) -> "MechanicalSystem":
        """The same system with other real (plant) parameter values."""
        return eqx.tree_at(lambda s: s.real, self, jnp.asarray(real, self.real.dtype))

    def with_nominal(self, nominal: ParamVector) -> "MechanicalSystem":
        """The same system with other nominal (believed) parameter values."""
        return eqx.tree_at(lambda s: s.nominal, self, jnp.asarray(nominal, self.nominal.dtype))

    # -- model terms for parameter vector theta --------------------------------------
    def mass(self, q: Vector, theta: ParamVector) -> Matrix:
        """``M(q)`` for the uncertain parameter values ``theta``, eq. (12)-(13)."""
        return self.mass_matrix(q, self.params(theta))

    def rho(self, q: Vector, theta: ParamVector) -> Vector:
        """``rho(q) = dV/dq``, by autodiff."""
        params = self.params(theta)
        return jax.grad(lambda q_: self.potential(q_, params))(q)

    def damping_matrix(self, q: Vector, qdot: Vector, theta: ParamVector) -> Matrix:
        """``D(q, q')`` for the uncertain parameter values ``theta``, eq. (12)."""
        return self.damping(q, qdot, self.params(theta))

    def hamiltonian(self, q: Vector, p: Vector, theta: ParamVector) -> Scalar:
        """``H(q, p) = 1/2 p^T M(q)^{-1} p + V(q)``."""
        params = self.params(theta)
        mass = self.mass_matrix(q, params)
        return 0.5 * p @ solve_spd(mass, p) + self.potential(q, params)

    def velocity(self, q: Vector, p: Vector, theta: ParamVector) -> Vector:
        """``q' = dH/dp = M(q)^{-1} p``."""
        return solve_spd(self.mass(q, theta), p)

    def hamiltonian_gradient_q(self, q: Vector, qdot: Vector, theta: ParamVector) -> Vector:
        """``dH/dq`` at momentum ``p = M(q) q'``.

        Uses the identity ``dH/dq = dV/dq - 1/2 d/dq [v^T M(q) v]`` with ``v = M^{-1} p``
        held fixed, which is what autodiff of ``H`` gives, without differentiating
        through the linear solve.
        """
        params = self.params(theta)
        if self.mass_form_gradient is not None:  # written out, no reverse pass
            return self.rho(q, theta) - 0.5 * self.mass_form_gradient(q, qdot, qdot, params)

        def kinetic_at_fixed_velocity(q_):
            if self.mass_action is not None:  # O(k), no k x k matrix to differentiate
                return 0.5 * qdot @ self.mass_action(q_, qdot, params)
            return 0.5 * quadratic(qdot, self.mass_matrix(q_, params), qdot)

        return self.rho(q, theta) - jax.grad(kinetic_at_fixed_velocity)(q)

    def momentum_rate(self, q: Vector, qdot: Vector, u: Vector, theta: ParamVector) -> Vector:
        """``p' = -dH/dq - D(q, q') q' + u``, eq. (12), at velocity ``q' = dH/dp``."""
        return (
            -self.hamiltonian_gradient_q(q, qdot, theta)
            - matvec(self.damping_matrix(q, qdot, theta), qdot)
            + u
        )

    def dynamics(self, q: Vector, p: Vector, u: Vector, theta: ParamVector):
        """Eq. (12)-(13): returns ``(q', p')`` for input ``u`` and parameters ``theta``."""
        qdot = self.velocity(q, p, theta)
        return qdot, self.momentum_rate(q, qdot, u, theta)


# -- eager validation (tier one: shapes and structure) ---------------------------------


def sample_points(system: MechanicalSystem, n: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = system.dof
    qs = rng.uniform(-np.pi, np.pi, size=(n, k))
    qs[0] = 0.0
    qdots = rng.normal(size=(n, k))
    return jnp.asarray(qs), jnp.asarray(qdots)


def _model_terms(system: MechanicalSystem, qs, qdots) -> dict:
    """``M``, ``D`` and ``V`` (and the mass action, where given) of the user's functions
    at the sample points, for the nominal and the real parameters (leading axes: point,
    then nominal/real), as NumPy arrays. One compiled program: called eagerly, every
    operation of the user's functions would compile on its own (about 20 ms each)."""
    return jax.tree.map(np.asarray, _model_terms_jit(system, qs, qdots))


@functools.partial(jit, one_shot=True)  # checked once: compiled for one evaluation
def _model_terms_jit(system: MechanicalSystem, qs, qdots):
    def at(q, qdot, theta):
        params = system.params(theta)
        terms = {
            "mass": system.mass_matrix(q, params),
            "damping": system.damping(q, qdot, params),
            "potential": system.potential(q, params),
        }
        if system.mass_action is not None:
            terms["action"] = system.mass_action(q, qdot, params)
        return terms

    thetas = jnp.stack([system.nominal, system.real])
    per_point = jax.vmap(at, in_axes=(None, None, 0))
    return jax.vmap(per_point, in_axes=(0, 0, None))(qs, qdots, thetas)


def _validate(system: MechanicalSystem) -> None:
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
                raise ValueError(
                    f"`mass_matrix` is not positive definite at q={q.round(3)} "
                    f"with the {label} parameters (smallest eigenvalue {smallest:.3g}). "
                    "Check the parameter values and the formula."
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
    if system.mass_form_gradient is not None:
        checks.append(_validate_form_gradient)
    if system.inertia_covector is not None and system.num_parameters:
        checks.append(_validate_covector)
    if system.inertial_torque is not None:
        checks.append(_validate_inertial_torque)
    # Each check compiles its function (a robot arm's: about a second each), and XLA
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


def _central_difference(fn, q, direction):
    h = _DIFFERENCE_STEP * (1.0 + float(jnp.max(jnp.abs(q))))
    return (fn(q + h * direction) - fn(q - h * direction)) / (2.0 * h)


def _check_close(given, expected, label: str, q) -> None:
    given, expected = np.asarray(given, float), np.asarray(expected, float)
    scale = float(np.max(np.abs(expected))) + 1e-12
    if given.shape != expected.shape or not (
        float(np.max(np.abs(given - expected))) <= _DIFFERENCE_RTOL * scale
    ):
        raise ValueError(f"{label}; it differs at q={np.asarray(q).round(3)}.")


def _validate_form_gradient(system: MechanicalSystem, q, vectors) -> None:
    """The system's `mass_form_gradient` against central differences of its own
    `mass_matrix` at one configuration, for distinct and for equal vectors."""
    params = system.params(system.real)
    x, y = vectors[:2]
    eye = np.eye(system.dof)
    for a, b in ((x, y), (x, x)):

        def form(q_, a=a, b=b):
            return float(quadratic(a, system.mass_matrix(q_, params), b))

        expected = [_central_difference(form, q, jnp.asarray(e)) for e in eye]
        _check_close(
            system.mass_form_gradient(q, a, b, params),
            expected,
            "`mass_form_gradient(q, x, y, params)` must equal d/dq (x^T M(q) y)",
            q,
        )


def _validate_covector(system: MechanicalSystem, q, vectors) -> None:
    """The system's `inertia_covector` against its own `mass_matrix` and `potential` at
    one configuration, every kind of term at once: the scalar is affine in each uncertain
    parameter, so a unit step in it gives its gradient exactly, and the ``M'`` and
    ``rho`` terms are central differences in ``q``."""
    x, y, u, w, g = vectors[:5]

    def scalar(theta):
        params = system.params(theta)

        def form(q_, a, b):
            return float(quadratic(a, system.mass_matrix(q_, params), b))

        def energy(q_):
            return float(system.potential(q_, params))

        return (
            form(q, x, y)
            + _central_difference(lambda r: form(r, w, y), q, u)
            + _central_difference(energy, q, g)
        )

    theta = system.real
    base = scalar(theta)
    expected = [scalar(theta.at[j].add(1.0)) - base for j in range(system.num_parameters)]
    given = system.inertia_covector(q, ((x, y),), ((w, u, y),), g, system.params(theta))
    _check_close(
        [given[n] for n in system.parameter_names],
        expected,
        "`inertia_covector` must equal the gradient in params of "
        "x^T M y + x^T M'[u] y + g^T rho (of `mass_matrix` and `potential`)",
        q,
    )


def _validate_inertial_torque(system: MechanicalSystem, q, vectors) -> None:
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
    _check_close(
        system.inertial_torque(q, a, u, w, params),
        expected,
        "`inertial_torque(q, a, u, w, params)` must equal M a + M'[u] w - 1/2 d/dq "
        "(u^T M u) + rho (of `mass_matrix` and `potential`)",
        q,
    )
