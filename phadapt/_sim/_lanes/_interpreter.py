"""`_Lanes`: the jaxpr interpreter that evaluates a single-member jaxpr element by
element on lanes of width ``n``."""

import math

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..._tracing import CALL_JAXPR_PARAM
from ._elements import (
    _BINARY,
    _ELEMENTWISE,
    _SUMS,
    _TRANSCENDENTAL,
    NotLaneable,
    _as_object_array,
    _constant,
    _fold_identity,
    _is_constant,
    _object_array,
    _operand_key,
)
from ._rules import _RULES
from ._transcendentals import (
    _SINCOS,
    _SMALL_SHIFT,
    _materialise,
    _shifted_sin_and_cos,
    _sin_and_cos,
)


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
