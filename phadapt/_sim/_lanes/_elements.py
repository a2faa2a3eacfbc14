"""What the interpreter holds per element: constants folded while tracing, the
elementwise primitives it binds on lanes, and the folds of identities."""

from collections.abc import Callable

import jax
import numpy as np
from jax import lax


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


_SUMS = frozenset({"add", "add_any", "sub"})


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
