"""Fully actuated port-Hamiltonian mechanical systems, eq. (12)-(13)."""

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete
from .._custom_types import (
    DampingFn,
    MassMatrixFn,
    Matrix,
    Params,
    ParamVector,
    PotentialFn,
    Scalar,
    Vector,
)
from ._fast_paths import RobotDynamics
from ._linalg import matvec, quadratic, solve_spd
from ._validation import validate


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
    - `fast_paths`: a `RobotDynamics` of written-out recursions (the mass action
      ``M(q) v``, ``d/dq (x^T M y)``, the parameter covector, the model terms of (30)) that
      the plant and the laws use instead of autodiff through ``M`` where given (the robots'
      chains); omitted, every product goes through `mass_matrix` and `potential`. Each
      one given is checked against them when the system is built.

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
    fast_paths: RobotDynamics = eqx.field(static=True)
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
        fast_paths: RobotDynamics | None = None,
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
        if fast_paths is not None and not isinstance(fast_paths, RobotDynamics):
            raise ValueError(
                f"`fast_paths` must be a RobotDynamics, got {type(fast_paths).__name__}."
            )
        self.fast_paths = RobotDynamics() if fast_paths is None else fast_paths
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
            validate(self)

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
        fast = self.fast_paths
        if fast.mass_form_gradient is not None:  # written out, no reverse pass
            return self.rho(q, theta) - 0.5 * fast.mass_form_gradient(q, qdot, qdot, params)

        def kinetic_at_fixed_velocity(q_):
            if fast.mass_action is not None:  # O(k), no k x k matrix to differentiate
                return 0.5 * qdot @ fast.mass_action(q_, qdot, params)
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
