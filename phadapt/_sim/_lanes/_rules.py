"""One rule per structural primitive (slices, reshapes, reductions, dot products), as
JAX registers its own rules per primitive, and the check that every per-member value
meets a primitive with a rule."""

from collections.abc import Callable

import jax.extend as jex
import numpy as np

from ..._tracing import CALL_JAXPR_PARAM
from ._elements import (
    _BINARY,
    _CUMULATIVE_TO_BINARY,
    _ELEMENTWISE,
    _REDUCTION_TO_BINARY,
    NotLaneable,
    _as_object_array,
    _constant,
    _is_constant,
    _object_array,
)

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
