"""The chunk engine: members solved in compiled, vmapped chunks split over the devices.

One chunk is one call of a compiled function of the member indices; its batch axis is
sharded over a `Mesh` of `jax.devices()` with ``shard_map`` (across hosts after
``jax.distributed.initialize()``: each process fills only its own shards). The last
chunk is padded, so one shape compiles once.
"""

import contextlib
import threading

import equinox as eqx
import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._misc import host_checked_jit, in_one_shot, jit, thread_setting
from .._sim import (
    NOISE_STREAM,
    NotLaneable,
    SolverOptions,
    initial_state,
    observed_members,
    own_steps_apply,
    solve_batch,
    solve_deployed,
    solve_own_steps,
    unrolled_stages,
)
from ._metrics import Metrics, member_metrics
from ._samplers import Sample, member_inputs

_AXIS = "batch"


def member_solution(
    system, controller, sample: Sample, ts, options: SolverOptions, deployment=None, key=None
):
    """One member: the plant ``system.with_real(theta)`` from ``(q0, p0)``, on lanes,
    under `deployment` (`key`: the member's sensor and disturbance noise)."""
    plant = system.with_real(sample.theta)
    x0 = initial_state(plant, controller, sample.q0, sample.p0)
    return solve_deployed(
        plant, controller, x0, ts, options=options, deployment=deployment, key=key, lanes=True
    )


def member_noise_key(key, index):
    """Member ``index``'s noise stream: ``fold_in(fold_in(key, index), NOISE_STREAM)``,
    apart from its sampler's draws and independent of chunking and devices."""
    return jax.random.fold_in(jax.random.fold_in(key, index), NOISE_STREAM)


def _member(system, controller, drawn, ts, options, tol, deployment, full):
    sample, safe, finite, noise = drawn
    sol = member_solution(system, controller, safe, ts, options, deployment, noise)
    metrics = member_metrics(sol, sample, safe, finite, tol)
    return (metrics, sol) if full else metrics


def _batch_last_members(
    system, controller, drawn, ts, options, tol, deployment, full, solve=solve_batch
):
    """The members of `drawn` in one batch-last solve: `solve_batch` (one shared step)
    or `solve_own_steps` (each member's own steps)."""
    del deployment
    sample, safe, finite, _ = drawn

    def x0(s):
        return initial_state(system.with_real(s.theta), controller, s.q0, s.p0)

    x0s = jax.vmap(x0)(safe)
    sols = solve(system, controller, x0s, ts, safe.theta, options=options)
    metrics = jax.vmap(member_metrics, in_axes=(0, 0, 0, 0, None))(
        sols, sample, safe, finite, tol
    )
    return (metrics, sols) if full else metrics


def _draws(dynamic, static, indices, mesh):
    """Each member's `member_inputs` and noise key (`member_noise_key`), the batch axis
    split over `mesh`; `dynamic` and `static` hold the system, controller, sampler and
    key alone (`_draw_args`), so the solver options or a deployment do not recompile it.

    A program of its own, compiled without LLVM's optimisation (`one_shot_compiles`):
    inside the chunk, XLA compiled the random-bit generator with the solve at full
    optimisation, a sizeable part of the chunk's compile, for draws that cost a few
    microseconds per member either way. The values are the sampler's, to rounding."""
    system, controller, sampler, key = eqx.combine(dynamic, static)

    def local(indices_):
        def one(i):
            sample, safe, finite = member_inputs(sampler, key, i, system, controller)
            return sample, safe, finite, member_noise_key(key, i)

        return jax.vmap(one)(indices_)

    return jax.shard_map(
        local, mesh=mesh, in_specs=PartitionSpec(_AXIS), out_specs=PartitionSpec(_AXIS)
    )(indices)


def _draw_args(args):
    """What `_draws` reads of the batch's arguments: system, controller, sampler, key."""
    return args[:4]


def _without_draws(args):
    """The batch's arguments with the sampler and key left out (the chunk takes their
    draws instead): another sampler then reuses the compiled chunk."""
    return (*args[:2], None, None, *args[4:])


def _chunk(dynamic, static, drawn, mesh, full, batching="per-member", unroll=True):
    """Solve the members `drawn` by `_draws`, the batch axis split over `mesh` by
    shard_map: with each member's own steps on lanes (`solve_own_steps`) where it
    applies, else `_member` vmapped (`unroll`: its solver's stages, `unrolled_stages`),
    or as one shared-step solve. The sampler and key in `dynamic` and `static` are None
    (`_without_draws`)."""

    def local(dynamic_, drawn_):
        system, controller, _, _, *rest = eqx.combine(dynamic_, static)
        if batching == "shared-step":
            return _batch_last_members(system, controller, drawn_, *rest, full)
        ts, options, _, deployment = rest
        if deployment is None and own_steps_apply(options):
            try:
                return _batch_last_members(
                    system, controller, drawn_, *rest, full, solve=solve_own_steps
                )
            except NotLaneable:
                pass  # a right-hand side that needs vmap: the vmapped solve below
        members = jax.tree.leaves(drawn_)[0].shape[0]
        with unrolled_stages(unroll), observed_members(members):
            return jax.vmap(lambda d: _member(system, controller, d, *rest, full))(drawn_)

    sharded = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(PartitionSpec(), PartitionSpec(_AXIS)),
        out_specs=PartitionSpec(_AXIS),
        check_vma=False,
    )
    out = sharded(dynamic, drawn)
    traced = getattr(_thread_state, "traced", None)
    if traced is not None:  # this runs while tracing: the lowering comes next
        _thread_state.lowering = traced
    return out


#: The event JAX records in the thread that lowered a program to MLIR, once it has.
LOWERED_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"


def _on_duration(event: str, duration: float, **kwargs) -> None:
    """Sets this thread's pending `signal_traced` event once its chunk is lowered: the
    lowering, like the trace, holds the GIL; XLA's compile after it does not."""
    if event != LOWERED_EVENT:
        return
    pending = getattr(_thread_state, "lowering", None)
    if pending is not None:
        _thread_state.lowering = None
        pending.set()


jax.monitoring.register_event_duration_secs_listener(_on_duration)


# One compiled entry point per chunk shape; trace counting lets the tests prove it.
_traced_chunk = eqx.debug.assert_max_traces(_chunk, max_traces=None)
_chunk_jit = host_checked_jit(_traced_chunk)
_draws_jit = in_one_shot(jit(_draws))


def mesh_of(devices) -> Mesh:
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (_AXIS,))


def _global_indices(indices: np.ndarray, mesh: Mesh):
    """The chunk's member indices as one global array sharded over the mesh (works
    across processes under ``jax.distributed``: each process fills its own shards)."""
    sharding = NamedSharding(mesh, PartitionSpec(_AXIS))
    return jax.make_array_from_callback(indices.shape, sharding, lambda idx: indices[idx])


def _to_host(tree):
    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


def _padded(indices: np.ndarray, size: int) -> np.ndarray:
    """Pad with copies of the first index: a copy never outlasts the slowest member."""
    pad = np.full(size - indices.shape[0], indices[0], indices.dtype)
    return np.concatenate([indices, pad])


def _host_part(out, count: int):
    """Bring one chunk's output to the host, dropping the padding; ``qbar_norm`` as float32."""
    out = jax.tree_util.tree_map(lambda x: x[:count], _to_host(out))
    if isinstance(out, Metrics):
        out = eqx.tree_at(lambda m: m.qbar_norm, out, out.qbar_norm.astype(np.float32))
    return out


class Stopped(Exception):
    """A batch run in a thread was asked to stop (`stop_when`) between two chunks."""


_thread_state = threading.local()


def stop_when(event: threading.Event):
    """Within this context, this thread's `run_chunks` raise `Stopped` before dispatching
    a chunk once `event` is set (the chunk in flight finishes, its checkpoint is written)."""
    return thread_setting(_thread_state, "stop", event)


@contextlib.contextmanager
def signal_traced(event: threading.Event):
    """Within this context, `event` is set as soon as this thread has traced and lowered
    a chunk, and in any case when the context ends (tracing and lowering hold the GIL:
    another thread that waits for `event` does not slow them down, and its own trace
    overlaps this chunk's XLA compile instead)."""
    try:
        with thread_setting(_thread_state, "traced", event):
            yield
    finally:
        _thread_state.lowering = None
        event.set()


def _raise_if_stopped() -> None:
    event = getattr(_thread_state, "stop", None)
    if event is not None and event.is_set():
        raise Stopped("stopped between chunks")


def run_chunks(
    dynamic,
    static,
    indices,
    chunk,
    mesh,
    full,
    progress,
    batching="per-member",
    saved=None,
    on_chunk=None,
    unroll=True,
):
    """Solve `indices` chunk by chunk. The next chunk is dispatched before the previous
    one is copied to the host, so host work overlaps the solve. `saved` maps a chunk's
    first position to its output from an earlier run (not solved again); `on_chunk(start,
    output)` is called with each newly solved chunk as soon as it is on the host;
    `unroll` as in `_chunk`."""
    from tqdm.auto import tqdm

    saved = {} if saved is None else saved
    pending, assembled = None, {}
    draw_args = _draw_args(dynamic), _draw_args(static)
    solve_args = _without_draws(dynamic), _without_draws(static)

    def store(start, part):
        # Into one preallocated array per output (filled chunk by chunk), not a list of
        # parts concatenated at the end, which would hold every result twice.
        if "out" not in assembled:
            assembled["out"] = jax.tree_util.tree_map(
                lambda x: np.empty((len(indices), *x.shape[1:]), x.dtype), part
            )

        def put(buffer, x):
            buffer[start : start + x.shape[0]] = x

        jax.tree_util.tree_map(put, assembled["out"], part)

    def finish(start, out, count):
        part = _host_part(out, count)
        if on_chunk is not None:
            on_chunk(start, part)
        store(start, part)
        if bar.postfix:
            bar.set_postfix_str("", refresh=False)
        bar.update(count)

    with tqdm(total=len(indices), disable=not progress, unit="traj", desc="monte carlo") as bar:
        for start in range(0, len(indices), chunk):
            _raise_if_stopped()
            part = indices[start : start + chunk]
            if start in saved:
                store(start, saved[start])
                bar.update(len(part))
                continue
            batch = _global_indices(_padded(part, chunk), mesh)
            if pending is None:
                # The first call traces and compiles (seconds to minutes, for a robot arm):
                # say so rather than sit at 0 %.
                bar.set_postfix_str("tracing and compiling")
            drawn = _draws_jit(*draw_args, batch, mesh)
            out = _chunk_jit(*solve_args, drawn, mesh, full, batching, unroll)
            if pending is not None:
                finish(*pending)
            pending = (start, out, len(part))
        if pending is not None:
            finish(*pending)
    return assembled["out"]


def chunk_size(chunk: int, n: int, num_devices: int) -> int:
    size = min(int(chunk), n)
    return -(-size // num_devices) * num_devices
