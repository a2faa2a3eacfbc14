"""A batch-last ``vmap`` for small right-hand sides: every array element becomes a lane.

``jax.vmap`` of the closed-loop right-hand side keeps each intermediate as a small
array (``[2, 2]``, ``[4]``) with a batch axis, and XLA:CPU spends most of the time
moving those (transposes inserted by the batching rules, the user's ``jnp.stack``,
autodiff's pads and slices): ~740 element moves for ~240 flops per member (see
benchmarks/README.md). `lane_vmap` instead traces the *single-member* function to a
jaxpr and evaluates it with every array element held separately: a value of shape
``S`` is a numpy object array of shape ``S`` whose entries are

- numpy scalars: constants known while tracing (iota, the zeros and ones of autodiff's
  tangent basis), folded on the spot, so ``0 * x`` and ``1 * x`` cost nothing;
- 0-d jax arrays: values shared by all members (gains, time);
- ``[N]`` jax arrays: one value per member, contiguous ("lanes").

Reshapes, slices, transposes and stacks then only rearrange Python references, and
what reaches XLA is elementwise arithmetic on contiguous ``[N]`` vectors, which it
fuses into a few loops: the code a person would write by hand in scalars. The user's
functions are unchanged (they stay plain JAX on small arrays).

Transcendental lanes are computed once and stored (`_materialise`), and on CPU ``sin``
and ``cos`` of the same float64 lane come together from one argument reduction as
arithmetic XLA vectorises (`_sincos`, within 1 ulp): XLA:CPU's own do not vectorise.
Where the sine and cosine of ``a`` are known, those of ``a + d`` for a small ``d`` (an
RK4 stage's angle) come from them by the angle-addition formulas
(`_shifted_sin_and_cos`, within 2 ulp).

Primitives outside the supported set (control flow, LAPACK, gathers with traced
indices) raise `NotLaneable`; callers then fall back to ``jax.vmap``. So do functions
whose element count makes unrolling unreasonable (`max_scalar_ops`).
"""

import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._misc import CALL_JAXPR_PARAM, BoundedCache


class NotLaneable(Exception):
    """The function uses something `lane_vmap` does not unroll (fall back to vmap)."""


#: Elementwise primitives, with the numpy function that folds them on constants
#: (``None``: not folded, bound on jax arrays instead).
_ELEMENTWISE: dict[str, Callable | None] = {
    "add": np.add,
    "add_any": np.add,
    "sub": np.subtract,
    "mul": np.multiply,
    "div": None,  # integer division rounds toward zero in lax, not in numpy
    "rem": None,
    "neg": np.negative,
    "max": np.maximum,
    "min": np.minimum,
    "pow": np.power,
    "sqrt": np.sqrt,
    "rsqrt": lambda x: 1 / np.sqrt(x),
    "cbrt": np.cbrt,
    "exp": np.exp,
    "exp2": np.exp2,
    "log": np.log,
    "log1p": np.log1p,
    "expm1": np.expm1,
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "asin": np.arcsin,
    "acos": np.arccos,
    "atan": np.arctan,
    "atan2": np.arctan2,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "asinh": np.arcsinh,
    "acosh": np.arccosh,
    "atanh": np.arctanh,
    "logistic": None,
    "abs": np.abs,
    "sign": np.sign,
    "floor": np.floor,
    "ceil": np.ceil,
    "round": None,
    "is_finite": np.isfinite,
    "square": np.square,
    "eq": np.equal,
    "ne": np.not_equal,
    "lt": np.less,
    "le": np.less_equal,
    "gt": np.greater,
    "ge": np.greater_equal,
    "and": np.bitwise_and,
    "or": np.bitwise_or,
    "xor": np.bitwise_xor,
    "not": np.invert,
    "select_n": None,  # special-cased
    "clamp": None,
    "convert_element_type": None,  # special-cased
    "integer_pow": None,  # special-cased
    "erf": None,
    "erfc": None,
    "erf_inv": None,
    "lgamma": None,
    "digamma": None,
    "nextafter": None,
    "reduce_precision": None,
    "copy": None,
    "copy_p": None,
    "stop_gradient": None,
}

#: Elementwise primitives too costly to recompute in each fusion that reads them.
_TRANSCENDENTAL = frozenset(
    "sin cos tan asin acos atan atan2 sinh cosh tanh asinh acosh atanh exp exp2 log "
    "log1p expm1 pow cbrt logistic erf erfc erf_inv lgamma digamma".split()
)


_REDUCTION_TO_BINARY = {
    "reduce_sum": "add",
    "reduce_max": "max",
    "reduce_min": "min",
    "reduce_prod": "mul",
    "reduce_and": "and",
    "reduce_or": "or",
}
_CUMULATIVE_TO_BINARY = {
    "cumsum": "add",
    "cummax": "max",
    "cummin": "min",
    "cumprod": "mul",
}


def _is_constant(element) -> bool:
    return isinstance(element, np.generic)


def _constant(value, dtype) -> np.generic:
    return np.asarray(value, dtype=dtype)[()]


def _object_array(shape, elements) -> np.ndarray:
    """An object array of `shape` holding `elements` (in C order) as they are."""
    out = np.empty(len(elements), dtype=object)
    for i, element in enumerate(elements):
        out[i] = element
    return out.reshape(shape)


def _as_object_array(value) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.dtype == object:
        return value
    return _object_array((), [value])


class _Lanes:
    """Evaluates jaxprs element by element on lanes of width ``n`` (see module doc)."""

    def __init__(self, n: int, max_scalar_ops: int):
        self.n = n
        self.budget = max_scalar_ops
        self.memo = {}
        self.made = {}  # id of a lane -> (primitive name, operands) it was made by

    # ---- one scalar operation --------------------------------------------------
    def to_jax(self, element, dtype, lane: bool):
        if _is_constant(element):
            element = jnp.asarray(element, dtype)
        if lane and element.ndim == 0:
            element = lax.broadcast_in_dim(element, (self.n,), ())
        return element

    def scalar(self, name: str, primitive, params, args, dtype):
        """One elementwise operation on elements, folding constants where it can."""
        if name in ("copy", "copy_p", "reduce_precision") or (
            name == "stop_gradient" and _is_constant(args[0])
        ):
            return args[0]
        if name == "convert_element_type":
            (x,) = args
            if _is_constant(x):
                return _constant(x, dtype)
            if x.dtype == dtype:
                return x
        elif name == "select_n" and _is_constant(args[0]):
            return args[1 + int(args[0])]
        elif name == "integer_pow" and _is_constant(args[0]):
            return _constant(args[0] ** params["y"], dtype)
        elif all(_is_constant(a) for a in args) and _ELEMENTWISE.get(name) is not None:
            return _constant(_ELEMENTWISE[name](*args), dtype)
        else:
            folded = _fold_identity(name, args, dtype)
            if folded is not None:
                return folded
        # Common subexpressions: the user's M(q) is evaluated many times over (at
        # nominal and estimated parameters, inside each derivative); bind each distinct
        # scalar operation once, so cos(q2) costs one pass over the lanes, not nine.
        try:
            key = (name, tuple(sorted(params.items())), tuple(map(_operand_key, args)))
            hash(key)
        except TypeError:
            key = None
        if key is not None and key in self.memo:
            return self.memo[key][0]
        self.budget -= 1
        if self.budget < 0:
            raise NotLaneable("too many scalar operations to unroll")
        lane = any(not _is_constant(a) and a.ndim == 1 for a in args)
        operands = [self.to_jax(a, a.dtype, lane) for a in args]
        if key is not None and lane and name in _SINCOS and operands[0].dtype == np.float64:
            # sin and cos of one lane share their argument reduction (`_sincos`); the
            # partner is kept for when the function asks for it (autodiff always does).
            shift = self.known_shift(args[0], key[1])
            if shift is None:
                pair = _sin_and_cos(operands[0])
            else:
                pair = _shifted_sin_and_cos(*shift, operands[0])
            for partner, value in zip(("sin", "cos"), pair, strict=True):
                self.memo[(partner,) + key[1:]] = (value, args)
            return self.memo[key][0]
        out = primitive.bind(*operands, **params)
        if lane and name in _TRANSCENDENTAL:
            out = _materialise(out)
        if key is not None:
            self.memo[key] = (out, args)  # args keep the ids in the key alive
            if lane and name in _SUMS | {"mul"}:
                self.made[id(out)] = (name, args)
        return out

    def known_shift(self, element, params):
        """``(sin a, cos a, d)`` where `element` is the lane sum ``a + d`` (or ``a - e``,
        then ``d = -e``) and the sine and cosine of ``a`` are already known, else None.

        A sampled plant's RK4 stages evaluate ``M(q + dt k)`` after ``M(q)``: the
        sine of each stage's angle is then the known one turned by a small ``d``. Only
        an offset that is a lane times a constant of at most `_SMALL_SHIFT` qualifies.
        """
        name, (x, y) = self.made.get(id(element), (None, (None, None)))
        if name not in _SUMS:
            return None
        candidates = [(x, y, -1.0)] if name == "sub" else [(x, y, 1.0), (y, x, 1.0)]
        for base, offset, sign in candidates:
            # Only an offset scaled down by a constant (a step size) is tried: another
            # sum (``q1 + q2``) would only add the run-time check of its size.
            if _is_constant(base) or self.scale(offset) > _SMALL_SHIFT:
                continue
            sin = self.memo.get(("sin", params, (_operand_key(base),)))
            cos = self.memo.get(("cos", params, (_operand_key(base),)))
            if sin is None or cos is None:
                continue
            d = self.to_jax(offset, offset.dtype, True)
            return sin[0], cos[0], d if sign > 0 else -d
        return None

    def scale(self, element) -> float:
        """``|c|`` where `element` is a lane times the constant ``c``, else infinity."""
        name, args = self.made.get(id(element), (None, ()))
        constants = [a for a in args if _is_constant(a)]
        if name != "mul" or len(constants) != 1:
            return np.inf
        return float(np.abs(constants[0]))

    def elementwise(self, name, primitive, params, arrays, dtypes):
        arrays = np.broadcast_arrays(*arrays)
        outs = [
            self.scalar(name, primitive, params, [a[index] for a in arrays], dtypes[0])
            for index in np.ndindex(arrays[0].shape)
        ]
        return [_object_array(arrays[0].shape, outs)]

    def fold(self, binary: str, elements, dtype):
        total = elements[0]
        for element in elements[1:]:
            total = self.scalar(binary, *_BINARY[binary], [total, element], dtype)
        return total

    # ---- one equation ------------------------------------------------------------
    def equation(self, eqn, inputs: list[np.ndarray]) -> list[np.ndarray]:
        name = eqn.primitive.name
        params = eqn.params
        dtypes = [v.aval.dtype for v in eqn.outvars]
        out_shapes = [tuple(v.aval.shape) for v in eqn.outvars]
        if name in _ELEMENTWISE:
            return self.elementwise(name, eqn.primitive, params, inputs, dtypes)
        if name in CALL_JAXPR_PARAM:
            sub = params[CALL_JAXPR_PARAM[name]]
            if isinstance(sub, jex.core.ClosedJaxpr):
                consts = [self.from_constant(c) for c in sub.consts]
                sub = sub.jaxpr
            else:
                consts = []
            return self.jaxpr(sub, consts, inputs)
        rule = _RULES.get(name)
        if rule is not None:
            return rule(self, name, inputs, params, dtypes, out_shapes)
        if not any(self.has_lanes(value) for value in inputs):
            return self.shared_equation(eqn, inputs)
        raise NotLaneable(f"primitive `{name}` on per-member values")

    def has_lanes(self, value: np.ndarray) -> bool:
        return any(not _is_constant(e) and e.ndim == 1 for e in value.reshape(-1))

    def shared_equation(self, eqn, inputs):
        """An equation on shared values only (say ``solve(Kd, Kp)``): bound as it is,
        once for all members, whatever the primitive."""
        arrays = []
        for value, var in zip(inputs, eqn.invars, strict=True):
            dtype = var.aval.dtype
            flat = [self.to_jax(e, dtype, lane=False) for e in value.reshape(-1)]
            arrays.append(jnp.reshape(jnp.stack(flat), value.shape) if value.ndim else flat[0])
        outs = eqn.primitive.bind(*arrays, **eqn.primitive.get_bind_params(eqn.params))
        outs = outs if eqn.primitive.multiple_results else [outs]
        return [self.from_constant(out) for out in outs]

    def pad(self, x, value, config):
        """``lax.pad``: low, high (negative: crop) and interior padding, axis by axis."""
        for axis, (low, high, interior) in enumerate(config):
            moved = np.moveaxis(x, axis, 0)
            filler = np.empty(moved.shape[1:], dtype=object)
            for index in np.ndindex(filler.shape):
                filler[index] = value
            slabs = []
            for i in range(moved.shape[0]):
                if i:
                    slabs += [filler] * interior
                slabs.append(_as_object_array(moved[i]))
            slabs = [filler] * max(low, 0) + slabs[max(-low, 0) :]
            slabs = slabs[: len(slabs) + high] if high < 0 else slabs + [filler] * high
            stacked = (
                np.stack(slabs) if slabs else np.empty((0, *moved.shape[1:]), dtype=object)
            )
            x = np.moveaxis(stacked, 0, axis)
        return x

    def dot_general(self, lhs, rhs, params, dtype):
        (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = params["dimension_numbers"]
        lhs_free = [d for d in range(lhs.ndim) if d not in (*lhs_contract, *lhs_batch)]
        rhs_free = [d for d in range(rhs.ndim) if d not in (*rhs_contract, *rhs_batch)]
        lhs_m = np.transpose(lhs, [*lhs_batch, *lhs_free, *lhs_contract])
        rhs_m = np.transpose(rhs, [*rhs_batch, *rhs_free, *rhs_contract])
        batch_shape = [lhs.shape[d] for d in lhs_batch]
        lf = [lhs.shape[d] for d in lhs_free]
        rf = [rhs.shape[d] for d in rhs_free]
        contract = math.prod(lhs.shape[d] for d in lhs_contract)
        lhs_m = lhs_m.reshape(math.prod(batch_shape), math.prod(lf), contract)
        rhs_m = rhs_m.reshape(math.prod(batch_shape), math.prod(rf), contract)
        outs = []
        for b in range(lhs_m.shape[0]):
            for i in range(lhs_m.shape[1]):
                for j in range(rhs_m.shape[1]):
                    terms = [
                        self.scalar(
                            "mul", *_BINARY["mul"], [lhs_m[b, i, c], rhs_m[b, j, c]], dtype
                        )
                        for c in range(contract)
                    ]
                    outs.append(
                        self.fold("add", terms, dtype) if terms else _constant(0, dtype)
                    )
        return _object_array((*batch_shape, *lf, *rf), outs)

    # ---- a whole jaxpr -----------------------------------------------------------
    def from_constant(self, value) -> np.ndarray:
        """A shared (not per-member) array as an object array of its elements."""
        if isinstance(value, jax.core.Tracer):
            shape = value.shape
            return _object_array(shape, [value[i] for i in np.ndindex(shape)])
        value = np.asarray(value)
        return _object_array(value.shape, list(value.reshape(-1)))

    def jaxpr(self, jaxpr, consts, args) -> list[np.ndarray]:
        env = {}

        def read(var):
            if isinstance(var, jex.core.Literal):
                return self.from_constant(np.asarray(var.val, var.aval.dtype))
            return env[var]

        for var, value in zip(jaxpr.constvars, consts, strict=True):
            env[var] = value
        for var, value in zip(jaxpr.invars, args, strict=True):
            env[var] = value
        for eqn in jaxpr.eqns:
            outs = self.equation(eqn, [read(v) for v in eqn.invars])
            for var, value in zip(eqn.outvars, outs, strict=True):
                if tuple(value.shape) != tuple(var.aval.shape):
                    raise AssertionError(
                        f"lane_vmap: `{eqn.primitive.name}` gave shape {value.shape}, "
                        f"expected {var.aval.shape}"
                    )
                env[var] = value
        return [read(v) for v in jaxpr.outvars]


def _binary(fn, example):
    """The primitive and the parameters (``out_dtype`` for ``mul``) of ``fn(a, b)``."""
    (eqn,) = jax.make_jaxpr(fn)(example, example).eqns
    return eqn.primitive, dict(eqn.params)


#: Binary primitives used to fold reductions, cumulative ops and dot products.
_BINARY = {
    "add": _binary(lax.add, 1.0),
    "mul": _binary(lax.mul, 1.0),
    "max": _binary(lax.max, 1.0),
    "min": _binary(lax.min, 1.0),
    "and": _binary(lax.bitwise_and, True),
    "or": _binary(lax.bitwise_or, True),
}


_SINCOS = ("sin", "cos")
_SUMS = frozenset({"add", "add_any", "sub"})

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
    is a boundary fusion cannot cross. On the 2R right-hand side: 68 -> 28 ns per
    member (benchmarks/README.md). Other backends get `lane` as it is (a GPU
    conditional would cost a device-to-host copy of the predicate).
    """

    def on_cpu(v):
        always = (v[0] == v[0]) | (v[0] != v[0])
        return lax.cond(always, lambda w: w, lambda w: -w, v)

    return lax.platform_dependent(lane, cpu=on_cpu, default=lambda v: v)


def _operand_key(element):
    if _is_constant(element):
        return ("constant", element.dtype.str, element.item())
    return ("traced", id(element))


def _fold_identity(name, args, dtype):
    """``x * 1 = x``, ``x * 0 = 0``, ``x + 0 = x`` and friends; None if none applies."""
    if len(args) != 2:
        return None
    if name in ("mul",):
        a, b = args
        for c, other in ((a, b), (b, a)):
            if _is_constant(c):
                if c == 0:
                    return _constant(0, dtype)
                if c == 1:
                    return other
    elif name in ("add", "add_any"):
        a, b = args
        if _is_constant(a) and a == 0:
            return b
        if _is_constant(b) and b == 0:
            return a
    elif name == "sub":
        a, b = args
        if _is_constant(b) and b == 0:
            return a
    elif name == "div":
        a, b = args
        if _is_constant(b) and b == 1:
            return a
        if _is_constant(a) and a == 0 and np.issubdtype(dtype, np.floating):
            return _constant(0, dtype)
    return None


# -- one rule per structural primitive, as JAX registers its own rules per primitive -----
#: ``name -> rule(lanes, name, inputs, params, dtypes, out_shapes) -> outputs``.
_RULES: dict[str, Callable] = {}


def _rule(*names):
    def register(fn):
        for n in names:
            _RULES[n] = fn
        return fn

    return register


@_rule("slice")
def _slice(lanes, name, inputs, params, dtypes, out_shapes):
    x = inputs[0]
    strides = params["strides"] or (1,) * x.ndim
    bounds = zip(params["start_indices"], params["limit_indices"], strides, strict=True)
    return [x[tuple(slice(s, e, st) for s, e, st in bounds)]]


@_rule("squeeze")
def _squeeze(lanes, name, inputs, params, dtypes, out_shapes):
    return [_as_object_array(np.squeeze(inputs[0], axis=tuple(params["dimensions"])))]


@_rule("reshape")
def _reshape(lanes, name, inputs, params, dtypes, out_shapes):
    if params.get("dimensions") is not None:
        raise NotLaneable("reshape with dimensions")
    return [inputs[0].reshape(params["new_sizes"])]


@_rule("broadcast_in_dim")
def _broadcast_in_dim(lanes, name, inputs, params, dtypes, out_shapes):
    x, shape = inputs[0], params["shape"]
    padded = [1] * len(shape)
    for i, d in enumerate(params["broadcast_dimensions"]):
        padded[d] = x.shape[i]
    return [np.broadcast_to(x.reshape(padded), shape)]


@_rule("transpose")
def _transpose(lanes, name, inputs, params, dtypes, out_shapes):
    return [np.transpose(inputs[0], params["permutation"])]


@_rule("rev")
def _rev(lanes, name, inputs, params, dtypes, out_shapes):
    return [np.flip(inputs[0], axis=tuple(params["dimensions"]))]


@_rule("concatenate")
def _concatenate(lanes, name, inputs, params, dtypes, out_shapes):
    return [np.concatenate(inputs, axis=params["dimension"])]


@_rule("stack")
def _stack(lanes, name, inputs, params, dtypes, out_shapes):
    return [np.stack(inputs, axis=params["axis"])]


@_rule("unstack")
def _unstack(lanes, name, inputs, params, dtypes, out_shapes):
    moved = np.moveaxis(inputs[0], params["axis"], 0)
    return [_as_object_array(moved[i]) for i in range(moved.shape[0])]


@_rule("split")
def _split(lanes, name, inputs, params, dtypes, out_shapes):
    cuts = np.cumsum(params["sizes"])[:-1]
    return list(np.split(inputs[0], cuts, axis=params["axis"]))


@_rule("pad")
def _pad(lanes, name, inputs, params, dtypes, out_shapes):
    return [lanes.pad(inputs[0], inputs[1][()], params["padding_config"])]


@_rule("iota")
def _iota(lanes, name, inputs, params, dtypes, out_shapes):
    shape, dim = params["shape"], params["dimension"]
    column = np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))])
    values = np.broadcast_to(column, shape)
    return [_object_array(shape, [_constant(v, dtypes[0]) for v in values.reshape(-1)])]


@_rule("dot_general")
def _dot_general(lanes, name, inputs, params, dtypes, out_shapes):
    return [lanes.dot_general(inputs[0], inputs[1], params, dtypes[0])]


@_rule("dynamic_slice")
def _dynamic_slice(lanes, name, inputs, params, dtypes, out_shapes):
    x, starts = inputs[0], inputs[1:]
    if not all(s.shape == () and _is_constant(s[()]) for s in starts):
        raise NotLaneable("dynamic_slice with traced indices")
    sizes = params["slice_sizes"]
    clipped = (
        (min(max(int(s[()]), 0), dim - size), size)
        for s, size, dim in zip(starts, sizes, x.shape, strict=True)
    )
    return [x[tuple(slice(s, s + size) for s, size in clipped)]]


def _reduce(lanes, name, inputs, params, dtypes, out_shapes):
    """``reduce_sum``, ``reduce_max``...: a fold of the binary operation over the axes."""
    x, axes = inputs[0], tuple(params["axes"])
    kept = [d for d in range(x.ndim) if d not in axes]
    moved = np.transpose(x, kept + list(axes)).reshape([x.shape[d] for d in kept] + [-1])
    binary = _REDUCTION_TO_BINARY[name]
    outs = [
        lanes.fold(binary, list(moved[index]), dtypes[0])
        for index in np.ndindex(moved.shape[:-1])
    ]
    return [_object_array(out_shapes[0], outs)]


def _cumulative(lanes, name, inputs, params, dtypes, out_shapes):
    """``cumsum``, ``cumprod``...: running binary operations along the axis."""
    axis, binary = params["axis"], _CUMULATIVE_TO_BINARY[name]
    moved = np.moveaxis(inputs[0], axis, -1)
    out = np.empty(moved.shape, dtype=object)
    order = list(range(moved.shape[-1]))
    order = order[::-1] if params["reverse"] else order
    for index in np.ndindex(moved.shape[:-1]):
        running = None
        for j in order:
            element = moved[index + (j,)]
            if running is None:
                running = element
            else:
                running = lanes.scalar(binary, *_BINARY[binary], [running, element], dtypes[0])
            out[index + (j,)] = running
    return [np.moveaxis(out, -1, axis)]


_RULES |= {name: _reduce for name in _REDUCTION_TO_BINARY}
_RULES |= {name: _cumulative for name in _CUMULATIVE_TO_BINARY}


def _check_per_member_primitives(jaxpr, lanes_in) -> list[bool]:
    """Raise `NotLaneable` before unrolling anything if a primitive `lane_vmap` has no
    rule for (a loop, a LAPACK call) reads a per-member value: which values depend on the
    members is followed through the jaxpr (and the jaxprs it calls) without evaluating
    it. Returns which outputs are per-member. (The walk would fail at the same equation,
    after unrolling everything before it: seconds for a robot arm's right-hand side.)"""
    per_member = {v for v, lane in zip(jaxpr.invars, lanes_in, strict=True) if lane}
    for eqn in jaxpr.eqns:
        reads = [not isinstance(v, jex.core.Literal) and v in per_member for v in eqn.invars]
        if not any(reads):
            continue
        name = eqn.primitive.name
        if name in CALL_JAXPR_PARAM:
            sub = eqn.params[CALL_JAXPR_PARAM[name]]
            sub = sub.jaxpr if isinstance(sub, jex.core.ClosedJaxpr) else sub
            outs = _check_per_member_primitives(sub, reads)
        elif name in _ELEMENTWISE or name in _RULES:
            outs = [True] * len(eqn.outvars)
        else:
            raise NotLaneable(f"primitive `{name}` on per-member values")
        per_member.update(v for v, lane in zip(eqn.outvars, outs, strict=True) if lane)
    return [not isinstance(v, jex.core.Literal) and v in per_member for v in jaxpr.outvars]


#: Above this many scalar operations per member, `lane_vmap` gives up (`NotLaneable`).
#: Measured right-hand sides of the adaptive closed loop: planar_2r 163, chain:4 2890,
#: chain:7 11769, a 2-joint Panda (URDF kinematics) 5136. Unrolled, that Panda chunk
#: exhausted 8 GB while compiling (2 cores, load 6-9); under vmap it compiled at 1.4 GB.
#: So the fast path is for small hand-sized models, where it wins most.
MAX_SCALAR_OPS = 4_000


def lane_vmap(
    fn: Callable, in_axes: Sequence[int | None], max_scalar_ops: int = MAX_SCALAR_OPS
) -> Callable:
    """``jax.vmap(fn, in_axes, out_axes=-1)`` for batch-last lanes, unrolled by element.

    `in_axes` has one entry per positional argument: ``-1`` (every array leaf of that
    argument has the batch as its last axis) or ``None`` (shared). Non-array leaves
    (an equinox module's functions) pass through as static. Every output leaf gets the
    batch as its last axis. Raises `NotLaneable` at trace time for functions it does
    not unroll (see the module docstring); `lane_vmap_or_vmap` falls back for you.
    """

    def batched(*args):
        if len(args) != len(in_axes):
            raise ValueError(f"expected {len(in_axes)} arguments, got {len(args)}")
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)
        axes = jax.tree.leaves(
            tuple(
                jax.tree.map(lambda _, a=a: a is not None, arg)
                for arg, a in zip(dynamic, in_axes, strict=True)
            )
        )
        widths = {leaf.shape[-1] for leaf, lane in zip(leaves, axes, strict=True) if lane}
        if len(widths) != 1:
            raise ValueError(f"batched leaves must share one last-axis size, got {widths}")
        (n,) = widths
        # The members' own types (weak types, shard_map's manual axes kept), so that a
        # jitted `fn` traced for one member reuses that trace here.
        structs = [
            jax.typeof(leaf).update(shape=leaf.shape[:-1] if lane else leaf.shape)
            for leaf, lane in zip(leaves, axes, strict=True)
        ]
        out_tree = []

        def member(*member_leaves):
            outs = fn(*eqx.combine(jax.tree.unflatten(treedef, member_leaves), static))
            flat, tree = jax.tree.flatten(outs)
            out_tree.append(tree)
            return flat

        closed = jax.make_jaxpr(member)(*structs)
        _check_per_member_primitives(closed.jaxpr, axes)
        lanes = _Lanes(n, max_scalar_ops)
        inputs = []
        for leaf, lane in zip(leaves, axes, strict=True):
            if lane:
                rows = jnp.reshape(leaf, (-1, n))
                shape = leaf.shape[:-1]
                inputs.append(_object_array(shape, [rows[i] for i in range(rows.shape[0])]))
            else:
                inputs.append(lanes.from_constant(leaf))
        consts = [lanes.from_constant(c) for c in closed.consts]
        outs = lanes.jaxpr(closed.jaxpr, consts, inputs)
        results = []
        for value, var in zip(outs, closed.jaxpr.outvars, strict=True):
            dtype = var.aval.dtype
            rows = [lanes.to_jax(e, dtype, lane=True) for e in value.reshape(-1)]
            stacked = jnp.stack(rows) if rows else jnp.zeros((0, n), dtype)
            results.append(stacked.reshape((*value.shape, n)))
        return jax.tree.unflatten(out_tree[0], results)

    return batched


def lane_vmap_or_vmap(fn: Callable, in_axes: Sequence[int | None]) -> Callable:
    """`lane_vmap` where it applies, else ``jax.vmap(fn, in_axes, out_axes=-1)``."""
    lanes = lane_vmap(fn, in_axes)
    fallback = jax.vmap(fn, in_axes=tuple(in_axes), out_axes=-1)

    def batched(*args):
        try:
            return lanes(*args)
        except NotLaneable:
            return fallback(*args)

    return batched


def _vmapped_on_lanes(call: Callable, per_member: tuple[int, ...] = ()) -> Callable:
    """``call(*arrays)``, whose vmap rule is `lane_vmap_or_vmap` with batch axes last.

    The batched function is jitted and kept per pattern of batched arguments, so that
    every use with one pattern (a solver's stages, its initial rate) shares one lane
    evaluation or one batching of the jaxpr. The arguments at `per_member` are batched
    even where the call shares them (broadcast), so that calls that differ only there
    (a shared start time against each member's own time) share that pattern too.
    """

    @jax.custom_batching.custom_vmap
    def batchable(*flat):
        return call(*flat)

    by_pattern = {}

    @batchable.def_vmap
    def rule(axis_size, in_batched, *flat):
        in_batched, flat = list(in_batched), list(flat)
        for i in per_member:
            if not in_batched[i]:
                flat[i] = jnp.broadcast_to(flat[i], (axis_size, *jnp.shape(flat[i])))
                in_batched[i] = True
        pattern = tuple(in_batched)
        batched = by_pattern.get(pattern)
        if batched is None:
            batched = jax.jit(lane_vmap_or_vmap(call, [-1 if b else None for b in pattern]))
            by_pattern[pattern] = batched
        last = [jnp.moveaxis(x, 0, -1) if b else x for x, b in zip(flat, pattern, strict=True)]
        outs = jax.tree.map(lambda y: jnp.moveaxis(y, -1, 0), batched(*last))
        return outs, jax.tree.map(lambda _: True, outs)

    return batchable


def lane_batched(fn: Callable, *, per_member: Sequence[int] = ()) -> Callable:
    """`fn` unchanged, except that under ``jax.vmap`` it is evaluated by `lane_vmap`.

    For code that is vmapped from outside (``jax.vmap`` of a solve over members): the
    batch axis of each batched array is moved last, the call goes through
    `lane_vmap_or_vmap` leaf by leaf, and the results are moved back. Reverse mode works
    and is batched the same way: a ``custom_vjp`` whose backward pass (the VJP of `fn`)
    is itself evaluated on lanes (``custom_vmap`` alone has no reverse mode). Forward
    mode (``jax.jvp`` through the wrapped function) is not available, as for any
    ``custom_vjp``; `phadapt.solve` therefore keeps the plain functions.

    The array leaves of the arguments at positions `per_member` are evaluated as
    per-member values under vmap even where a call shares them (say the time of a
    right-hand side, shared at the solver's start, each member's own in its steps):
    one batched trace then serves both.
    """

    cache = BoundedCache(_CACHE_SIZE)

    def wrapped(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)
        key = _static_key(treedef, static)
        differentiable = cache.get(key) if key is not None else None
        if differentiable is None:
            counts = [len(jax.tree.leaves(arg)) for arg in dynamic]
            starts = np.cumsum([0, *counts])
            forced = tuple(
                int(i) for p in per_member for i in range(starts[p], starts[p] + counts[p])
            )
            differentiable = _differentiable_on_lanes(fn, treedef, static, len(leaves), forced)
            if key is not None:
                cache[key] = differentiable
        return differentiable(*leaves)

    return wrapped


#: Compiled-function handles kept per wrapped function (systems and controllers in use).
_CACHE_SIZE = 32


def _static_key(treedef, static):
    """A hashable key of the call's structure and non-array arguments, or None."""
    static_leaves, static_def = jax.tree.flatten(static)
    key = (treedef, static_def, tuple(static_leaves))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _differentiable_on_lanes(fn, treedef, static, num, per_member=()):
    """`fn` on the flat array leaves: lane-batched under vmap, with its reverse mode.

    Wrapped in ``jax.jit`` and kept per call structure, so that the solver's repeated
    uses of the same right-hand side (its stages, the initial rate, the observation)
    reuse one trace, and vmap's batching of it, instead of unrolling it on lanes again.
    """

    @jax.jit
    def call(*flat):
        return fn(*eqx.combine(jax.tree.unflatten(treedef, flat), static))

    def pullback(*flat_and_cotangent):
        flat, cotangent = flat_and_cotangent[:num], flat_and_cotangent[num]
        return jax.vjp(call, *flat)[1](cotangent)

    forward = _vmapped_on_lanes(call, per_member)
    backward = _vmapped_on_lanes(pullback, per_member)

    @jax.custom_vjp
    def differentiable(*flat):
        return forward(*flat)

    def fwd(*flat):
        return forward(*flat), flat

    def bwd(flat, cotangent):
        return tuple(backward(*flat, cotangent))

    differentiable.defvjp(fwd, bwd)
    return jax.jit(differentiable)
