"""Which uncertain parameters a trajectory can identify: rank, null space, base parameters.

With a regressor ``Y`` stacked over samples (the joint-torque regressor `torque_regressor`,
or the paper's ``Delta`` of eq. (31) along a closed-loop solution), ``Y z`` is all the data
can see of ``z``. The Gramian ``W = sum_s Y_s^T Y_s`` is singular exactly when some
combination of parameters leaves every sample unchanged; the adaptive law (34) can then
not make ``zbar -> 0`` along those directions (persistency of excitation, Theorem 3).

Base parameters (Gautier, "Numerical calculation of the base inertial parameters of
robots", J. Robotic Systems 8(4), 1991; Gautier & Khalil 1990): choose ``r = rank Y``
independent columns ``Y_I``; every other column is ``Y_D = Y_I K``, so

    Y z = Y_I (z_I + K z_D) = Y_I beta,

and ``beta = z_I + K z_D`` are the identifiable combinations. Gautier chooses ``I`` by QR
with column pivoting (``method="pivoted"``); ``method="ordered"`` (default) takes columns
in the order given, keeping each one that adds to the rank, so listing a link's parameters
before a payload's expresses the payload through the link.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._systems import MechanicalSystem, inverse_dynamics


def torque_regressor(system: MechanicalSystem, q, qdot, qddot, theta=None):
    """``Y(q, q', q'') = d tau / d theta`` (k x m), ``tau`` of `inverse_dynamics`: constant
    in ``theta`` under A.4, so ``tau = tau(0) + Y theta``.

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `q`, `qdot`, `qddot`: one sample, shape ``(k,)`` each.
    - `theta`: where the Jacobian is taken (default ``system.nominal``; any value under A.4).

    **Returns:** ``Y``, shape ``(k, m)``.
    """
    theta = system.nominal if theta is None else theta
    return jax.jacfwd(lambda th: inverse_dynamics(system, th, q, qdot, qddot))(theta)


@dataclasses.dataclass(frozen=True)
class Identifiability:
    """What a stacked regressor says about the parameters.

    **Fields:**

    - `parameter_names`: the column names.
    - `rank`: of ``Y`` (equivalently of ``W``).
    - `singular_values`: of ``Y`` with unit-norm columns (scale free; the rank test),
      largest first. `gramian`: ``W = sum Y_s^T Y_s`` in the parameters' own units.
    - `null_space`: ``(m, m - rank)`` orthonormal (in the scaled coordinates mapped back,
      then orthonormalised): ``Y n = 0`` for each column ``n``.
    - `independent`: the names of ``z_I``; `dependent`: ``{name: {independent: K}}``, each
      dependent column ``Y_d = sum_i K_id Y_i`` (an empty dict: a column of zeros, a
      parameter that has no effect at all).
    """

    parameter_names: tuple[str, ...]
    rank: int
    singular_values: np.ndarray
    gramian: np.ndarray
    null_space: np.ndarray
    independent: tuple[str, ...]
    dependent: dict

    def base_parameters(self, theta) -> np.ndarray:
        """``beta = z_I + K z_D`` for a parameter vector in `parameter_names` order."""
        value = dict(zip(self.parameter_names, np.asarray(theta, float), strict=True))
        beta = {n: value[n] for n in self.independent}
        for d, combination in self.dependent.items():
            for i, coefficient in combination.items():
                beta[i] += coefficient * value[d]
        return np.asarray([beta[n] for n in self.independent])

    def groups(self, tol: float = 1e-9) -> list[str]:
        """The base parameters as readable sums, e.g. ``"panda_link7.m + 1 payload.m"``."""
        out = []
        for i in self.independent:
            terms = [i] + [
                f"{c:+.6g} {d}"
                for d, combination in self.dependent.items()
                for n, c in combination.items()
                if n == i and abs(c) > tol
            ]
            out.append(" ".join(terms))
        return out


def identifiability(
    regressors, parameter_names, *, rtol: float = 1e-8, method: str = "ordered"
) -> Identifiability:
    """Rank, null space and base parameters of a stacked regressor.

    **Arguments:**

    - `regressors`: shape ``(n, k, m)`` (n samples of a ``k x m`` regressor) or
      ``(n k, m)``.
    - `parameter_names`: the ``m`` column names.
    - `rtol`: a scaled singular value (or, for ``"ordered"``, the part of a unit column not
      explained by the columns before it) below this counts as zero.
    - `method`: ``"ordered"`` (keep the earliest independent columns, in the order of
      `parameter_names`) or ``"pivoted"`` (column-pivoted QR).

    **Returns:** an `Identifiability`.

    **Raises:** `ValueError` for a shape that does not match `parameter_names`, repeated
    names, a regressor with no rows or with NaN or inf, an `rtol` that is not a finite
    number >= 0, or an unknown `method`.
    """
    names = tuple(parameter_names)
    y = np.asarray(regressors, float)
    y = y.reshape(-1, y.shape[-1])
    m = len(names)
    if y.shape[1] != m:
        raise ValueError(f"The regressor has {y.shape[1]} columns for {m} parameter names.")
    if len(set(names)) != m:
        repeated = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"`parameter_names` must be distinct; repeated: {repeated}.")
    if y.shape[0] == 0:
        raise ValueError("The regressor has no rows: give at least one sample.")
    if not np.all(np.isfinite(y)):
        rows = np.flatnonzero(~np.all(np.isfinite(y), axis=1))
        raise ValueError(
            f"The regressor holds NaN or inf (rows {rows[:10].tolist()}): check the samples."
        )
    try:
        tolerance = float(rtol)
    except (TypeError, ValueError):
        tolerance = np.nan
    if not 0 <= tolerance < np.inf:
        raise ValueError(f"`rtol` must be a finite number >= 0, got {rtol!r}.")
    if method not in ("ordered", "pivoted"):
        raise ValueError(f"`method` must be 'ordered' or 'pivoted', got {method!r}.")
    import scipy.linalg  # here, not at import: `import phadapt` need not load scipy

    norms = np.linalg.norm(y, axis=0)
    active = norms > 0
    scaled = y / np.where(active, norms, 1.0)
    singular = np.linalg.svd(scaled, compute_uv=False)
    rank = int(np.sum(singular > rtol * max(singular[0], 1e-300)))
    if method == "pivoted":
        _, _, pivots = scipy.linalg.qr(scaled, mode="economic", pivoting=True)
        chosen = sorted(int(p) for p in pivots[:rank])
    else:
        chosen = _ordered_columns(scaled, active, rtol)
    others = [j for j in range(m) if j not in chosen]
    coefficients = (
        np.linalg.lstsq(y[:, chosen], y[:, others], rcond=None)[0] if chosen else None
    )
    dependent = {}
    for col, j in enumerate(others):
        if not active[j]:
            dependent[names[j]] = {}
            continue
        dependent[names[j]] = {
            names[i]: float(coefficients[row, col])
            for row, i in enumerate(chosen)
            if abs(coefficients[row, col]) > 1e-12 * (norms[j] / norms[i])
        }
    null = np.zeros((m, len(others)))
    for col, j in enumerate(others):
        null[j, col] = -1.0
        for row, i in enumerate(chosen):
            null[i, col] = coefficients[row, col] if active[j] else 0.0
    null = scipy.linalg.orth(null) if others else null
    return Identifiability(
        parameter_names=names,
        rank=rank if method == "pivoted" else len(chosen),
        singular_values=singular,
        gramian=y.T @ y,
        null_space=null,
        independent=tuple(names[i] for i in chosen),
        dependent=dependent,
    )


def _ordered_columns(scaled, active, rtol):
    basis = np.zeros((scaled.shape[0], 0))
    chosen = []
    for j in range(scaled.shape[1]):
        if not active[j]:
            continue
        residual = scaled[:, j]
        for _ in range(2):  # Gram-Schmidt twice: orthogonal to working precision
            residual = residual - basis @ (basis.T @ residual)
        size = np.linalg.norm(residual)
        if size > rtol:
            chosen.append(j)
            basis = np.concatenate([basis, (residual / size)[:, None]], axis=1)
    return chosen


def identifiable_parameters(
    system: MechanicalSystem, q, qdot, qddot, *, rtol: float = 1e-8, method: str = "ordered"
) -> Identifiability:
    """`identifiability` of the joint-torque regressor (`torque_regressor`) at samples
    ``q, q', q''`` (one jitted, vmapped evaluation).

    For the paper's regressor (31) along a closed-loop solution, stack
    ``jax.vmap(lambda t, q, y: phadapt.regressor(system, trajectory, gains, t, q, y))``
    over the solution and call `identifiability` with ``system.parameter_names``.

    **Arguments:**

    - `system`: the `MechanicalSystem`.
    - `q`, `qdot`, `qddot`: samples of shape ``(n, k)``.
    - `rtol`, `method`: as `identifiability`.

    **Returns:** an `Identifiability`.

    **Raises:** `ValueError` for samples of the wrong shape or of different counts (and
    as `identifiability`).
    """
    q, qdot, qddot = (jnp.asarray(a, float) for a in (q, qdot, qddot))
    for label, a in (("q", q), ("qdot", qdot), ("qddot", qddot)):
        if a.ndim != 2 or a.shape[1] != system.dof:
            raise ValueError(f"`{label}` must have shape (n, {system.dof}), got {a.shape}.")
    if not q.shape == qdot.shape == qddot.shape:
        raise ValueError(
            f"`q`, `qdot` and `qddot` must hold the same samples, got {q.shape[0]}, "
            f"{qdot.shape[0]} and {qddot.shape[0]}."
        )
    stack = jax.jit(jax.vmap(lambda a, b, c: torque_regressor(system, a, b, c)))(q, qdot, qddot)
    return identifiability(stack, system.parameter_names, rtol=rtol, method=method)
