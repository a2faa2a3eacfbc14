"""``sin`` and ``cos`` of a float64 lane from one argument reduction (fdlibm), turned
by a small shift where the unshifted pair is known, and transcendental lanes stored
once instead of recomputed in each fusion."""

import math

import jax
import jax.numpy as jnp
from jax import lax

_SINCOS = ("sin", "cos")

# fdlibm's kernels (FreeBSD msun k_sin.c, k_cos.c) and its two-constant reduction by
# pi/2 (e_rem_pio2.c, the medium case): |error| < 1 ulp of the result for |x| <
# `_SINCOS_LIMIT`, except within a few ulp of a nonzero multiple of pi/2, where the
# absolute error stays below 1e-20 (tests/test_lanes.py).
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_HI = 1.57079632673412561417e00  # 33 bits: j * _PIO2_HI is exact for |j| < 2**20
_PIO2_LO = 6.07710050650619224932e-11
#: Beyond it (or for NaN and inf) a lane takes ``lax.sin`` and ``lax.cos``.
_SINCOS_LIMIT = 2.0**19 * math.pi / 2


def _sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin x, cos x)`` of a float64 lane with one argument reduction, as arithmetic
    XLA:CPU vectorises (its own ``sin`` and ``cos`` do not vectorise)."""
    j = jnp.round(x * _INV_PIO2)
    r0 = x - j * _PIO2_HI
    w = j * _PIO2_LO
    r = r0 - w
    tail = (r0 - r) - w
    z = r * r
    z2 = z * z
    v = z * r
    s1, s2, s3, s4, s5, s6 = _S
    rs = s2 + z * (s3 + z * s4) + z * z2 * (s5 + z * s6)
    sin_r = r - ((z * (0.5 * tail - v * rs) - tail) - v * s1)
    c1, c2, c3, c4, c5, c6 = _C
    rc = z * (c1 + z * (c2 + z * c3)) + z2 * z2 * (c4 + z * (c5 + z * c6))
    half = 0.5 * z
    one_minus = 1.0 - half
    cos_r = one_minus + (((1.0 - one_minus) - half) + (z * rc - r * tail))
    quadrant = j - 4.0 * jnp.floor(0.25 * j)  # 0, 1, 2, 3
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin_x = jnp.where(odd, cos_r, sin_r)
    cos_x = jnp.where(odd, sin_r, cos_r)
    sin_x = jnp.where(quadrant >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


def _sin_and_cos(lane: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin, cos)`` of a float64 lane. On CPU: `_sincos` when every element is within
    `_SINCOS_LIMIT`, else XLA's own; the conditional also materialises both (as
    `_materialise`). Elsewhere ``lax.sin`` and ``lax.cos``."""

    def xla(v):
        return lax.sin(v), lax.cos(v)

    def on_cpu(v):
        return lax.cond(jnp.all(jnp.abs(v) < _SINCOS_LIMIT), _sincos, xla, v)

    return lax.platform_dependent(lane, cpu=on_cpu, default=xla)


#: Below it, `_shifted_sin_and_cos` turns a known sine and cosine by ``d``.
_SMALL_SHIFT = 2.0**-5


def _shifted_sin_and_cos(sin_a, cos_a, d, x):
    """``(sin x, cos x)`` for ``x = a + d`` from ``sin a``, ``cos a`` and a small ``d``.

    The angle-addition formulas with ``sin d`` and ``cos d - 1`` by their Taylor series
    (``|d| < _SMALL_SHIFT``: the remainders are below 3e-22): about half the
    arithmetic of `_sincos`, within 2 ulp of the sine of the exact sum (1e-17 absolute
    next to its zeros, where ``sin a`` carries an ulp of its own). A lane of
    larger ``|d|`` (or NaN) sends all lanes to `_sin_and_cos` of ``x``. On CPU only, as
    `_sin_and_cos`; elsewhere ``lax.sin`` and ``lax.cos`` of ``x``.
    """

    def turned(sin_a, cos_a, d, _):
        z = d * d
        sin_d = d + d * z * (-1 / 6 + z * (1 / 120 + z * (-1 / 5040 + z * (1 / 362880))))
        cos_d_minus_1 = z * (-1 / 2 + z * (1 / 24 + z * (-1 / 720 + z * (1 / 40320))))
        return (
            sin_a + (sin_a * cos_d_minus_1 + cos_a * sin_d),
            cos_a + (cos_a * cos_d_minus_1 - sin_a * sin_d),
        )

    def direct(sin_a, cos_a, d, x):
        return _sin_and_cos(x)

    def on_cpu(sin_a, cos_a, d, x):
        small = jnp.all(jnp.abs(d) < _SMALL_SHIFT)
        return lax.cond(small, turned, direct, sin_a, cos_a, d, x)

    return lax.platform_dependent(
        sin_a, cos_a, d, x, cpu=on_cpu, default=lambda s, c, d, v: (lax.sin(v), lax.cos(v))
    )


def _materialise(lane: jax.Array) -> jax.Array:
    """`lane` computed once and stored, not recomputed inside every consumer (CPU).

    XLA:CPU's loop fusion recomputes a cheap-looking producer (``cos`` counts as cheap)
    in each fusion that reads it, here once per output row of the right-hand side;
    ``lax.optimization_barrier`` is removed on CPU before fusion. A conditional whose
    predicate is always true but not provably so (``x == x or x != x``, NaN included)
    is a boundary fusion cannot cross (see benchmarks/README.md). Other backends get `lane` as it is (a GPU
    conditional would cost a device-to-host copy of the predicate).
    """

    def on_cpu(v):
        always = (v[0] == v[0]) | (v[0] != v[0])
        return lax.cond(always, lambda w: w, lambda w: -w, v)

    return lax.platform_dependent(lane, cpu=on_cpu, default=lambda v: v)
