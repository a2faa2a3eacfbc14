"""Small dense linear algebra for mass matrices, written without LAPACK.

Under ``vmap`` on CPU, jaxlib's batched LAPACK kernels split the batch over XLA's intra-op
thread pool from inside a pool worker and wait there; on small closed loops that stalled
XLA:CPU for good (benchmarks/README.md). These routines are elementwise arithmetic that
XLA fuses and vectorises over the batch instead.
"""

import jax
import jax.numpy as jnp

from .._custom_types import Array, Bool, Float, Matrix, Scalar, Vector


def matvec(a: Matrix, x: Vector) -> Vector:
    """``a @ x`` as multiplies and adds: under ``vmap`` XLA fuses them with their
    neighbours, where a batched ``dot_general`` of a tiny matrix, or a sum over its
    rows, is a separate kernel."""
    total = a[..., 0] * x[..., 0]
    for j in range(1, a.shape[-1]):
        total = total + a[..., j] * x[..., j]
    return total


def quadratic(x: Vector, a: Matrix, y: Vector) -> Scalar:
    """``x^T a y`` (fusible, see `matvec`)."""
    return jnp.sum(x[:, None] * a * y[None, :])


#: Up to this size, `solve_spd` eliminates in unrolled scalar operations. Not raised to 8
#: for 7-DoF arms: their closed loop is far beyond what the lanes fast path unrolls
#: (`phadapt._sim._lanes.MAX_SCALAR_OPS`), so they run under vmap either way (measured on
#: the Panda: unrolled on lanes its right-hand side did not compile in 6 minutes).
SMALL_SOLVE = 4


def solve_spd(a: Matrix, b: Vector) -> Vector:
    """``a^{-1} b`` for a symmetric positive definite ``a`` (a mass matrix).

    For ``k <= SMALL_SOLVE`` an unrolled ``L D L^T`` elimination (no pivoting needed for
    SPD, no square roots): elementwise operations that fuse under ``vmap``, where LAPACK
    would be called once per batch member. Larger ``k``: `_cholesky_solve` (loops, no
    LAPACK).
    """
    k = a.shape[0]
    if k > SMALL_SOLVE:
        return _cholesky_solve(a, b)
    low = [[None] * k for _ in range(k)]
    diag = [None] * k
    for j in range(k):
        diag[j] = a[j, j] - sum((low[j][m] ** 2 * diag[m] for m in range(j)), 0.0)
        for i in range(j + 1, k):
            off = a[i, j] - sum((low[i][m] * low[j][m] * diag[m] for m in range(j)), 0.0)
            low[i][j] = off / diag[j]
    z = [None] * k
    for i in range(k):
        z[i] = b[i] - sum((low[i][m] * z[m] for m in range(i)), 0.0)
    x = [None] * k
    for i in reversed(range(k)):
        x[i] = z[i] / diag[i] - sum((low[m][i] * x[m] for m in range(i + 1, k)), 0.0)
    return jnp.stack(x)


def _cholesky_solve(a: Matrix, b: Vector) -> Vector:
    """``a^{-1} b`` by a Cholesky factorisation written as three ``fori_loop``s.

    Not LAPACK on purpose (see the module docstring): k steps of elementwise work
    vectorised over the batch.
    """
    k = a.shape[0]
    index = jnp.arange(k)

    def column(j, low):
        before = jnp.where(index < j, low[j], 0.0)  # row j of L, columns < j
        pivot = jnp.sqrt(a[j, j] - jnp.sum(before**2))
        below = (a[:, j] - low @ before) / pivot
        return low.at[:, j].set(jnp.where(index > j, below, jnp.where(index == j, pivot, 0.0)))

    low = jax.lax.fori_loop(0, k, column, jnp.zeros_like(a))

    def forward(i, z):
        return z.at[i].set((b[i] - low[i] @ jnp.where(index < i, z, 0.0)) / low[i, i])

    def backward(m, x):
        i = k - 1 - m
        return x.at[i].set((z[i] - low[:, i] @ jnp.where(index > i, x, 0.0)) / low[i, i])

    z = jax.lax.fori_loop(0, k, forward, jnp.zeros_like(b))
    return jax.lax.fori_loop(0, k, backward, jnp.zeros_like(b))


def positive_definite(a: Matrix) -> Bool[Array, ""]:
    """Whether the symmetric ``a`` is positive definite: every pivot of its ``L D L^T``
    elimination (no pivoting; a ``fori_loop``, no LAPACK) is positive."""
    k = a.shape[0]
    index = jnp.arange(k)

    def column(j, carry):
        low, pivots = carry
        row = jnp.where(index < j, low[j], 0.0)  # L[j, :j]
        pivot = a[j, j] - jnp.sum(row**2 * pivots)
        safe = jnp.where(pivot > 0, pivot, 1.0)
        below = (a[:, j] - low @ (row * pivots)) / safe
        low = low.at[:, j].set(jnp.where(index > j, below, jnp.where(index == j, 1.0, 0.0)))
        return low, pivots.at[j].set(pivot)

    _, pivots = jax.lax.fori_loop(0, k, column, (jnp.zeros_like(a), jnp.zeros(k, a.dtype)))
    return jnp.all(pivots > 0)


def smallest_eigenvalue(sym: Float[Array, "k k"]) -> Float[Array, ""]:
    """``lambda_min`` of a symmetric matrix: closed form for ``k <= 2``, else bisection.

    Not LAPACK's ``eigvalsh`` (see the module docstring). Bisection between the Gershgorin bound and the smallest
    diagonal entry, on "``sym - lambda I`` is positive definite" (all ``L D L^T``
    pivots positive, Sylvester's criterion): 64 halvings, to rounding.
    """
    k = sym.shape[0]
    if k == 1:
        return sym[0, 0]
    if k == 2:
        mean = 0.5 * (sym[0, 0] + sym[1, 1])
        half_gap = 0.5 * (sym[0, 0] - sym[1, 1])
        return mean - jnp.sqrt(half_gap**2 + sym[0, 1] ** 2)
    diag = jnp.diagonal(sym)
    radius = jnp.sum(jnp.abs(sym), axis=1) - jnp.abs(diag)

    def halve(_, bounds):
        low, high = bounds
        mid = 0.5 * (low + high)
        above = positive_definite(sym - mid * jnp.eye(k, dtype=sym.dtype))
        return jnp.where(above, mid, low), jnp.where(above, high, mid)

    low, high = jax.lax.fori_loop(0, 64, halve, (jnp.min(diag - radius), jnp.min(diag)))
    return 0.5 * (low + high)
