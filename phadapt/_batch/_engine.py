"""The chunk engine: members solved in compiled, vmapped chunks split over the devices.

One chunk is one call of a compiled function of the member indices; its batch axis is
sharded over a `Mesh` of `jax.devices()` with ``shard_map`` (across hosts after
``jax.distributed.initialize()``: each process fills only its own shards). The last
chunk is padded, so one shape compiles once.
"""

import contextlib
import functools
import threading

import equinox as eqx
import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._compile import host_checked_jit, jit
from .._sim import (
    NOISE_STREAM,
    NotLaneable,
    SolverOptions,
    initial_state,
    solve_batch,
    solve_deployed,
    solve_own_steps,
)
from .._sim._batching import AbstractBatching, OwnSteps, SharedStep
from ._metrics import Metrics, member_metrics
from ._samplers import Sample, Sampler, member_inputs

_AXIS = "batch"


class MemberProblem(eqx.Module):
    """What every member of a batch shares: the closed loop, how members are drawn, the
    save times, the solver options, the settling tolerance and the deployment."""

    system: object
    controller: object
    sampler: Sampler | None
    key: object
    ts: object
    options: SolverOptions
    settle_tol: object
    deployment: object

    def draws_only(self) -> "MemberProblem":
        """The parts the draws read (system, controller, sampler, key): another solver
        option or deployment does not recompile them."""
        return MemberProblem(
            self.system, self.controller, self.sampler, self.key, None, None, None, None
        )

    def without_draws(self) -> "MemberProblem":
        """The problem with the sampler and key left out (the chunk takes their draws
        instead): another sampler then reuses the compiled chunk."""
        return eqx.tree_at(
            lambda p: (p.sampler, p.key), self, (None, None), is_leaf=lambda x: x is None
        )


def member_solution(
    problem: MemberProblem,
    sample: Sample,
    key,
    *,
    unroll_stages: bool = True,
    observed_members: int = 1,
):
    """One member of `problem`: the plant ``system.with_real(theta)`` from ``(q0, p0)``,
    on lanes, under the problem's deployment (`key`: the member's sensor and disturbance
    noise); `unroll_stages` and `observed_members` as in `solve_on_lanes`."""
    plant = problem.system.with_real(sample.theta)
    x0 = initial_state(plant, problem.controller, sample.q0, sample.p0)
    return solve_member(
        problem.system,
        problem.controller,
        x0,
        sample.theta,
        problem.ts,
        problem.options,
        problem.deployment,
        key,
        lanes=True,
        unroll_stages=unroll_stages,
        observed_members=observed_members,
    )


def solve_member(
    system,
    controller,
    x0,
    theta,
    ts,
    options: SolverOptions,
    deployment=None,
    key=None,
    *,
    lanes: bool,
    unroll_stages: bool = True,
    observed_members: int = 1,
):
    """One member from its flat initial state `x0`: the plant ``system.with_real(theta)``
    under `deployment` (`solve_deployed`; `key`: its sensor and disturbance noise), the
    continuous loop on lanes with `lanes` (`unroll_stages`, `observed_members` as in
    `solve_on_lanes`). Monte Carlo and tuning members are solved here."""
    return solve_deployed(
        system.with_real(theta),
        controller,
        x0,
        ts,
        options=options,
        deployment=deployment,
        key=key,
        lanes=lanes,
        unroll_stages=unroll_stages,
        observed_members=observed_members,
    )


def member_noise_key(key, index):
    """Member ``index``'s noise stream: ``fold_in(fold_in(key, index), NOISE_STREAM)``,
    apart from its sampler's draws and independent of chunking and devices."""
    return jax.random.fold_in(jax.random.fold_in(key, index), NOISE_STREAM)


def _vmapped_members(problem: MemberProblem, drawn, full, unroll_stages: bool):
    """The members of `drawn`, each its own solve, vmapped."""
    members = jax.tree.leaves(drawn)[0].shape[0]

    def one(drawn_):
        sample, safe, finite, noise = drawn_
        sol = member_solution(
            problem, safe, noise, unroll_stages=unroll_stages, observed_members=members
        )
        metrics = member_metrics(sol, sample, safe, finite, problem.settle_tol)
        return (metrics, sol) if full else metrics

    return jax.vmap(one)(drawn)


def _batch_last_members(problem: MemberProblem, drawn, full, solve):
    """The members of `drawn` in one batch-last solve: `solve_batch` (one shared step)
    or `solve_own_steps` (each member's own steps)."""
    system, controller = problem.system, problem.controller
    sample, safe, finite, _ = drawn

    def x0(s):
        return initial_state(system.with_real(s.theta), controller, s.q0, s.p0)

    x0s = jax.vmap(x0)(safe)
    sols = solve(system, controller, x0s, problem.ts, safe.theta, options=problem.options)
    metrics = jax.vmap(member_metrics, in_axes=(0, 0, 0, 0, None))(
        sols, sample, safe, finite, problem.settle_tol
    )
    return (metrics, sols) if full else metrics


def _draws(dynamic, static, indices, mesh):
    """Each member's `member_inputs` and noise key (`member_noise_key`), the batch axis
    split over `mesh`; `dynamic` and `static` hold the `MemberProblem.draws_only`, so the
    solver options or a deployment do not recompile it.

    A program of its own, compiled for one evaluation (LLVM unoptimised): inside the
    chunk, XLA compiled the random-bit generator with the solve at full optimisation, a
    sizeable part of the chunk's compile, for draws that cost a few microseconds per
    member either way. The values are the sampler's, to rounding."""
    problem = eqx.combine(dynamic, static)
    system, controller, sampler, key = (
        problem.system,
        problem.controller,
        problem.sampler,
        problem.key,
    )

    def local(indices_):
        def one(i):
            sample, safe, finite = member_inputs(sampler, key, i, system, controller)
            return sample, safe, finite, member_noise_key(key, i)

        return jax.vmap(one)(indices_)

    return jax.shard_map(
        local, mesh=mesh, in_specs=PartitionSpec(_AXIS), out_specs=PartitionSpec(_AXIS)
    )(indices)


def _members(problem: MemberProblem, drawn, full, batching: AbstractBatching):
    """The members `drawn` solved as `batching` says."""
    if isinstance(batching, SharedStep):
        return _batch_last_members(problem, drawn, full, solve_batch)
    vmapped = batching
    if isinstance(batching, OwnSteps):
        own_steps = functools.partial(
            solve_own_steps, members_per_loop=batching.members_per_loop
        )
        try:
            return _batch_last_members(problem, drawn, full, own_steps)
        except NotLaneable:
            pass  # a right-hand side that needs vmap: `otherwise`
        vmapped = batching.otherwise
    # Unrolled stages pay in a vmapped solve that runs long, not in one compiled to run
    # once, where compiling them is most of the cost.
    unroll = vmapped.unroll_stages and not batching.compile_once
    return _vmapped_members(problem, drawn, full, unroll)


def _chunk(dynamic, static, drawn, mesh, full, batching: AbstractBatching):
    """Solve the members `drawn` by `_draws` as `batching` says, the batch axis split
    over `mesh` by shard_map. `dynamic` and `static` hold the
    `MemberProblem.without_draws`."""

    def local(dynamic_, drawn_):
        return _members(eqx.combine(dynamic_, static), drawn_, full, batching)

    sharded = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(PartitionSpec(), PartitionSpec(_AXIS)),
        out_specs=PartitionSpec(_AXIS),
        check_vma=False,
    )
    out = sharded(dynamic, drawn)
    _lowering_signals.arm()  # this runs while tracing: the lowering comes next
    return out


#: The event JAX records in the thread that lowered a program to MLIR, once it has.
LOWERED_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"


class _LoweringSignals:
    """The `traced` events of the `run_chunks` calls waiting for their first chunk to be
    lowered, by thread: JAX reports a lowering in the thread that lowered, without
    saying which program. A chunk's trace arms its thread's event as it ends (programs
    lowered while it traces do not count); the lowering that follows sets it."""

    def __init__(self):
        self._lock = threading.Lock()
        self._expected, self._armed = {}, {}

    @contextlib.contextmanager
    def expect(self, event: threading.Event):
        thread = threading.get_ident()
        with self._lock:
            self._expected[thread] = event
        try:
            yield
        finally:
            with self._lock:
                self._expected.pop(thread, None)
                self._armed.pop(thread, None)

    def arm(self) -> None:
        thread = threading.get_ident()
        with self._lock:
            event = self._expected.pop(thread, None)
            if event is not None:
                self._armed[thread] = event

    def lowered(self) -> None:
        with self._lock:
            event = self._armed.pop(threading.get_ident(), None)
        if event is not None:
            event.set()


_lowering_signals = _LoweringSignals()


def _on_duration(event: str, duration: float, **kwargs) -> None:
    """Sets a waiting `traced` event once its chunk is lowered: the lowering, like the
    trace, holds the GIL; XLA's compile after it does not."""
    if event == LOWERED_EVENT:
        _lowering_signals.lowered()


jax.monitoring.register_event_duration_secs_listener(_on_duration)


# One compiled entry point per chunk shape; trace counting lets the tests prove it.
_traced_chunk = eqx.debug.assert_max_traces(_chunk, max_traces=None)
_chunk_jit = host_checked_jit(_traced_chunk)
_draws_jit = jit(_draws, one_shot=True)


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
        # A diverged member's norm beyond float32's range is inf (the member is flagged).
        with np.errstate(over="ignore"):
            norm = out.qbar_norm.astype(np.float32)
        out = eqx.tree_at(lambda m: m.qbar_norm, out, norm)
    return out


class Stopped(Exception):
    """A batch run was asked to stop (`run_chunks`'s `stop`) between two chunks."""


def run_chunks(
    problem: MemberProblem,
    indices,
    *,
    chunk: int,
    mesh,
    batching: AbstractBatching,
    full: bool = False,
    progress: bool = False,
    saved=None,
    on_chunk=None,
    stop: threading.Event | None = None,
    traced: threading.Event | None = None,
):
    """Solve the members `indices` of `problem`, `chunk` at a time, as `batching` says;
    per-member metrics, and with `full` their solutions too.

    The next chunk is dispatched before the previous one is copied to the host, so host
    work overlaps the solve. `saved` maps a chunk's first position to its output from an
    earlier run (not solved again); `on_chunk(start, output)` is called with each newly
    solved chunk as soon as it is on the host. `stop`: once set, `Stopped` is raised
    before the next chunk is dispatched (the chunk in flight finishes, its checkpoint is
    written). `traced`: set as soon as the first chunk has been traced and lowered, and in
    any case when this returns (tracing and lowering hold the GIL: another thread that
    waits for it does not slow them down, and its own trace overlaps this XLA compile).
    """
    from tqdm.auto import tqdm

    saved = {} if saved is None else saved
    pending, assembled = None, {}
    draw_args = eqx.partition(problem.draws_only(), eqx.is_array)
    solve_args = eqx.partition(problem.without_draws(), eqx.is_array)
    chunk_jit = _chunk_jit.one_shot if batching.compile_once else _chunk_jit

    filled = np.zeros(len(indices), bool)

    def store(start, part):
        # Into one preallocated array per output (filled chunk by chunk), not a list of
        # parts concatenated at the end, which would hold every result twice. NaN (or
        # zero) until filled, and every row's filling tracked: nothing uninitialised
        # can reach a result.
        if "out" not in assembled:
            assembled["out"] = jax.tree_util.tree_map(
                lambda x: np.full((len(indices), *x.shape[1:]), _unfilled(x.dtype), x.dtype),
                part,
            )
        rows = min(chunk, len(indices) - start)

        def put(buffer, x):
            x = np.asarray(x)
            if x.shape != (rows, *buffer.shape[1:]) or x.dtype != buffer.dtype:
                raise ValueError(
                    f"The chunk of members {start}..{start + rows - 1} has an output of "
                    f"shape {x.shape} and dtype {x.dtype}, the run's others "
                    f"{(rows, *buffer.shape[1:])} and {buffer.dtype}."
                )
            buffer[start : start + rows] = x

        jax.tree_util.tree_map(put, assembled["out"], part)
        filled[start : start + rows] = True

    def finish(start, out, count):
        part = _host_part(out, count)
        if on_chunk is not None:
            on_chunk(start, part)
        store(start, part)
        if bar.postfix:
            bar.set_postfix_str("", refresh=False)
        bar.update(count)

    def solve(drawn):
        if traced is None or traced.is_set():
            return chunk_jit(*solve_args, drawn, mesh, full, batching)
        try:
            with _lowering_signals.expect(traced):
                return chunk_jit(*solve_args, drawn, mesh, full, batching)
        finally:
            traced.set()  # a chunk found compiled was not lowered now: set all the same

    try:
        with tqdm(
            total=len(indices), disable=not progress, unit="traj", desc="monte carlo"
        ) as bar:
            for start in range(0, len(indices), chunk):
                if stop is not None and stop.is_set():
                    raise Stopped("stopped between chunks")
                part = indices[start : start + chunk]
                if start in saved:
                    store(start, saved[start])
                    bar.update(len(part))
                    continue
                batch = _global_indices(_padded(part, chunk), mesh)
                if pending is None:
                    # The first call traces and compiles (seconds to minutes, for a robot
                    # arm): say so rather than sit at 0 %.
                    bar.set_postfix_str("tracing and compiling")
                drawn = _draws_jit(*draw_args, batch, mesh)
                out = solve(drawn)
                if pending is not None:
                    finish(*pending)
                pending = (start, out, len(part))
            if pending is not None:
                finish(*pending)
    finally:
        if traced is not None:
            traced.set()
    if not filled.all():  # a bug, not an input: never return a member not solved
        raise RuntimeError(f"members {np.flatnonzero(~filled)[:5].tolist()}... not filled")
    return assembled["out"]


def _unfilled(dtype):
    return np.nan if np.issubdtype(dtype, np.inexact) else 0


def chunk_size(chunk: int, n: int, num_devices: int) -> int:
    size = min(int(chunk), n)
    return -(-size // num_devices) * num_devices
