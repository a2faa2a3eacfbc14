"""`lane_vmap` and its wrappers: the batch-last vmap built on the interpreter, and
`lane_batched`, its ``custom_vmap``/``custom_vjp`` form for code vmapped from outside,
with its cache of compiled handles."""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._tracing import BoundedCache
from ._elements import NotLaneable, _object_array
from ._interpreter import _Lanes
from ._rules import _check_per_member_primitives

#: Above this many scalar operations per member, `lane_vmap` gives up (`NotLaneable`):
#: unrolled, a large model's chunk takes far more memory to compile than under vmap, so
#: the fast path is for small hand-sized models, where it wins most (the right-hand
#: sides measured: benchmarks/README.md).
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
