"""Batch Monte Carlo of the closed loop over initial errors and real parameters.

One member = one closed-loop solve (`phadapt.solve`) of the plant ``system.with_real(theta)``
from ``(q0, p0)`` under a controller that only knows the nominal model. Members are
drawn from ``jax.random.fold_in(key, index)``, solved in chunks by one compiled, vmapped
function whose batch axis is split over the devices (`_engine`), and reduced to
per-member metrics inside the compiled function; full trajectories are kept only for
requested indices.
"""

import os
import pathlib
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._controllers import AbstractController
from .._misc import as_numbers, is_integer
from .._sim import (
    ClosedLoopSolution,
    Deployment,
    SolverOptions,
    Status,
    check_closed_loop,
    check_deployment,
    check_key,
    check_save_grid,
    solver_options,
)
from .._systems import MechanicalSystem
from ._checkpoint import ChunkStore, fingerprint
from ._engine import chunk_size, mesh_of, run_chunks
from ._metrics import Metrics
from ._samplers import RadialSampler, Sampler, UniformSampler
from ._summary import save_results, summarize

#: Members x simulated seconds from which a run unrolls the solver's stages: unrolled, the
#: paper's 2R loop runs ~13 % faster per member but compiles ~2 s longer (and loads from
#: the compilation cache ~0.3 s longer), which ~8192 members over 40 s pay back
#: (benchmarks/README.md, "Unrolled stages where they pay").
UNROLL_MIN_MEMBER_SECONDS = 8192 * 40.0


class MonteCarloResult(eqx.Module):
    """Per-member results of `monte_carlo` (numpy arrays, leading axis: member index).

    Each field of `metrics` is also an attribute of the result (``result.settling_time``
    is ``result.metrics.settling_time``); `summary()` gives the statistics of
    summary.json (`summarize`) and `save(out)` writes ``results.npz`` and
    ``summary.json``.

    **Fields:**

    - `ts`: the save times of ``||qbar||``.
    - `metrics`: a `Metrics` of numpy arrays.
    - `trajectory_indices`, `trajectories`: the members whose full `ClosedLoopSolution`
      was kept (leading axis: `trajectory_indices`), or None.
    - `parameter_names`: the columns of the parameter arrays.
    - `settle_tol`: the settling tolerance used [rad].
    - `info`: configuration and timings.
    """

    ts: np.ndarray
    metrics: Metrics
    trajectory_indices: np.ndarray
    trajectories: ClosedLoopSolution | None
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    settle_tol: float = eqx.field(static=True)
    info: dict = eqx.field(static=True)

    def __getattr__(self, name):
        # Only reached when normal lookup fails: forward the per-member metrics.
        if name.startswith("__") or name == "metrics":
            raise AttributeError(name)
        if name in Metrics.__dataclass_fields__:
            return getattr(self.metrics, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    @property
    def succeeded(self) -> np.ndarray:
        return self.status == Status.SUCCESS

    @property
    def failed_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.succeeded)

    def summary(self, max_listed: int = 1000) -> dict:
        """n, n_failed, the failed members (index, status, inputs), percentiles of each
        metric over the successful members only, and `info` (timings, configuration)."""
        return summarize(self, max_listed)

    def save(self, out) -> pathlib.Path:
        """Write ``results.npz`` (per-member arrays) and ``summary.json`` into the folder
        `out` (`save_results`; `ValueError` if `out` is empty or a file)."""
        return save_results(self, out)


def check_inputs(system, controller, n, chunk, ts, settle_tol):
    if not isinstance(system, MechanicalSystem):
        raise ValueError(f"`system` must be a MechanicalSystem, got {type(system).__name__}.")
    if not isinstance(controller, AbstractController):
        raise ValueError(
            f"`controller` must be an AbstractController, got {type(controller).__name__}."
        )
    check_closed_loop(system, controller)
    for name, value in (("n", n), ("chunk", chunk)):
        if not (is_integer(value) and value >= 1):
            raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
    if ts.ndim != 1 or ts.shape[0] < 2 or not np.all(np.diff(ts) > 0) or ts[0] != 0:
        raise ValueError(
            "`ts` must be a strictly increasing 1-D array of >= 2 times from 0 (members "
            "start at t = 0), and `t1` must be positive."
        )
    if not (np.isfinite(settle_tol) and settle_tol > 0):
        raise ValueError(f"`settle_tol` must be positive, got {settle_tol}.")


def check_batch_arguments(sampler, n, key, trajectories) -> None:
    """`monte_carlo`'s sampler and randomness: a callable sampler (a `RadialSampler` with
    at least `n` distinct members), a JAX `key`, and a sequence of `trajectories`
    indices."""
    if not callable(sampler):
        raise ValueError(
            "`sampler` must be a function sampler(key, index, system, controller) -> "
            f"Sample (e.g. UniformSampler()), got {type(sampler).__name__}."
        )
    if isinstance(sampler, RadialSampler) and n > sampler.num_members:
        raise ValueError(
            f"n={n} members, but the RadialSampler has {sampler.num_members} "
            f"({len(sampler.radii)} radii x {sampler.num_directions} directions): the rest "
            "would repeat its last radius."
        )
    check_key(key)
    if isinstance(trajectories, str) or not hasattr(trajectories, "__iter__"):
        raise ValueError(
            f"`trajectories` must be a sequence of member indices, got {trajectories!r}."
        )


def check_memory(system: MechanicalSystem, n: int, num_save: int) -> None:
    """Refuse, before computing, a batch whose per-member results cannot fit in memory."""
    k, m = system.dof, system.num_parameters
    per_member = 8 * (4 * k + 3 * m + 16) + 4 * int(num_save)
    try:
        available = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not on POSIX: no check
        return
    if int(n) * per_member > available:
        raise ValueError(
            f"n={n} members need about {int(n) * per_member / 1e9:.3g} GB for their "
            f"results ({per_member} bytes each) and this machine has "
            f"{available / 1e9:.3g} GB: run fewer members (several runs with other seeds)."
        )


def monte_carlo(
    system: MechanicalSystem,
    controller: AbstractController,
    n: int,
    *,
    key: jax.Array | None = None,
    sampler: Sampler | None = None,
    t1: float = 40.0,
    num_save: int = 401,
    ts=None,
    settle_tol: float = 0.01,
    options: SolverOptions | None = None,
    chunk: int = 1024,
    trajectories: Sequence[int] = (),
    devices=None,
    progress: bool = True,
    batching: str = "per-member",
    checkpoint_dir=None,
    deployment: Deployment | None = None,
) -> MonteCarloResult:
    """Solve the closed loop of `controller` on `n` randomly drawn plants and initial states.

    **Main arguments:**

    - `system`: any `MechanicalSystem`; its nominal values are what the controller knows,
      each member's plant is ``system.with_real(theta)`` with ``theta`` from the sampler.
    - `controller`: any `AbstractController` (e.g. `AdaptivePH`, `NominalTracking`).
    - `n`: the number of members. Member ``i`` is drawn from
      ``jax.random.fold_in(key, i)``, so the draws do not depend on `chunk` or `devices`
      (the numbers only to rounding, see Determinism below).
    - `key`: the randomness, a ``jax.random.key`` (``None``: ``jax.random.key(0)``).
    - `sampler`: ``sampler(key, index, system, controller) -> Sample(q0, p0, theta)``, a
      traceable function for one member; default ``UniformSampler()`` (qbar(0) within
      +-0.5 rad, p0 = 0, real parameters within +-20 % of ``system.real``).

    **Other arguments:**

    - `t1`, `num_save` or `ts`: the horizon from 0 and the grid on which ``||qbar||`` is
      saved for `qbar_max`, `settling_time` and envelopes (integrals are exact, in-ODE).
    - `settle_tol`: the settling tolerance on ``||qbar||`` [rad].
    - `options`: a `SolverOptions`; default ``solver_options("batch")`` (Tsit5 + PID, rtol
      1e-6, atol 1e-8, dt0 0.01, 16384 steps; ``solver_options(fixed_step=h)`` for
      constant steps).
    - `chunk`: members per compiled call (rounded up to a multiple of the device count;
      the last chunk is padded, so one shape compiles once). Memory grows with
      ``chunk * len(ts)``; under vmap every member of a chunk steps until the slowest
      one finishes, so very large chunks waste work.
    - `trajectories`: member indices whose full `ClosedLoopSolution` is kept.
    - `devices`: devices to split each chunk over (default: all, ``jax.devices()``;
      across hosts after ``jax.distributed.initialize()``).
    - `progress`: show a tqdm bar over chunks.
    - `batching`: ``"per-member"`` (default): each member its own adaptive solve. Where
      the closed loop's right-hand side runs on lanes and the options allow
      (`phadapt._sim.own_steps_apply`: an explicit Runge-Kutta solver, a PID controller,
      a given `dt0`; the defaults do), the members of a device's share take their own
      steps together in batch-last loops of up to 256 members (`solve_own_steps`): the
      steps and numbers of the vmapped solve to rounding, faster; otherwise the solve
      is vmapped.
      ``"shared-step"``: each device's share of a chunk as ONE solve with a batch-last
      state and the step set by the worst finite member's error
      (`phadapt.solve_batch`, the right-hand side unrolled on batch-last lanes; faster on
      CPU, see benchmarks/README.md; no member less accurate). A member whose state
      becomes non-finite is flagged on its own, but the members of a shard share the step
      count: one very stiff member slows its shard, and reaching `max_steps` fails the
      whole shard. `num_steps` is the shared count; kept `trajectories` come from their
      own solve (equal within tolerance). Where per-member solves are vmapped, a run
      of at least 8192 members x 40 s (counted as members x simulated seconds) unrolls
      the solver's stages, which runs faster and compiles longer; smaller runs keep
      diffrax's stage loop (the results differ by rounding).
    - `deployment`: a `Deployment` (sampled-data control, sensors, actuators, trajectory
      initialization from each member's initial state); ``None``: the continuous loop.
      Member ``i``'s noise comes from ``fold_in(fold_in(key, i), NOISE_STREAM)``, so it
      too is independent of `chunk` and `devices`. Needs ``batching="per-member"``.

    - `checkpoint_dir`: a folder where each completed chunk is saved as it finishes
      (`phadapt._batch._checkpoint`); a later call with the same folder and the same
      configuration solves only the missing chunks and returns a result bitwise equal
      to an uninterrupted run (another configuration raises `ValueError`).

    **Determinism.** Member ``i`` always gets the same draw. With the same chunk size
    and device count (the same per-device batch) results are bitwise equal from run to
    run and across resumes; another per-device batch size can let XLA vectorise the
    lanes differently, which moves results by rounding only (relative differences up to
    ~1e-11 in the statistics; the tests check 1e-9).

    **Returns:** a `MonteCarloResult`. Failed members (``status != 0``: max steps reached,
    solver failure, non-finite input or state) are kept with their status and excluded
    from `MonteCarloResult.summary` statistics, which counts and lists them.

    **Raises:** `ValueError` for a `system` or `controller` of the wrong type or a
    controller built for a system of other sizes, a non-positive `n` or `chunk`, a
    non-positive `t1`, `num_save` not an integer >= 2, save times that do not start at 0
    and increase, a non-positive `settle_tol`, an unknown `batching`, `options` that are
    not a `SolverOptions`, a `sampler` that is not callable (or a `RadialSampler` with
    fewer than `n` members), a `key` that is not a ``jax.random.key``, a `deployment`
    that does not fit the system, or `trajectories` that are not a sequence of indices in
    ``[0, n)``.
    """
    start = time.perf_counter()
    if ts is None:
        check_save_grid(0.0, t1, num_save)
        ts = np.linspace(0.0, float(t1), int(num_save))
    else:
        ts = as_numbers(ts, message=f"`ts` must be an array of times, got {ts!r}.")
    check_inputs(system, controller, n, chunk, ts, settle_tol)
    check_memory(system, n, ts.shape[0])
    if batching not in ("per-member", "shared-step"):
        raise ValueError(f'`batching` must be "per-member" or "shared-step", got {batching!r}.')
    sampler = UniformSampler() if sampler is None else sampler
    check_batch_arguments(sampler, n, key, trajectories)
    key = jax.random.key(0) if key is None else key
    options = solver_options("batch") if options is None else options
    if not isinstance(options, SolverOptions):
        raise ValueError(f"`options` must be a SolverOptions, got {type(options).__name__}.")
    deployment = check_deployment(deployment, ts, system)
    if deployment is not None and batching != "per-member":
        raise ValueError('A `deployment` needs batching="per-member".')
    mesh = mesh_of(devices)
    size = chunk_size(chunk, n, mesh.size)
    tol = jnp.asarray(settle_tol)
    args = (system, controller, sampler, key, jnp.asarray(ts), options, tol, deployment)
    dynamic, static = eqx.partition(args, eqx.is_array)
    keep = np.asarray(sorted(set(int(i) for i in trajectories)), dtype=np.int64)
    if keep.size and (keep.min() < 0 or keep.max() >= n):
        raise ValueError(f"`trajectories` indices must lie in [0, {n}), got {keep.tolist()}.")
    store = saved = None
    if checkpoint_dir is not None:
        config = fingerprint(args, n, size, mesh.size, batching)
        store = ChunkStore(checkpoint_dir, config)
        saved = store.load()
    metrics = run_chunks(
        dynamic,
        static,
        np.arange(n),
        size,
        mesh,
        False,
        progress,
        batching,
        saved=saved,
        on_chunk=None if store is None else store.save,
        unroll=n * float(ts[-1] - ts[0]) >= UNROLL_MIN_MEMBER_SECONDS,
    )
    wall = time.perf_counter() - start
    sols = None
    if keep.size:
        tsize = chunk_size(keep.size, keep.size, mesh.size)
        _, sols = run_chunks(
            dynamic, static, keep, tsize, mesh, True, False, batching, unroll=False
        )
    info = {
        "n": int(n),
        "controller": type(controller).__name__,
        "chunk": int(size),
        "devices": int(mesh.size),
        "batching": batching,
        "deployment": describe(deployment),
        "balance": _balance(controller, deployment),
        "t1": float(ts[-1]),
        "num_save": int(ts.shape[0]),
        "wall_time_s": wall,
        "trajectories_per_second": n / wall,
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
    }
    return _result(metrics, ts, keep, sols, system, settle_tol, info)


def describe(deployment) -> dict | None:
    """The deployment as plain JSON values (for summary.json)."""
    if deployment is None:
        return None
    sensor, actuator = deployment.sensor, deployment.actuator
    dist = actuator.disturbance
    return {
        "sample_rate": deployment.sample_rate,
        "delay_samples": deployment.delay_samples,
        "substeps": deployment.substeps,
        "q_noise": np.asarray(sensor.q_noise, float).tolist(),
        "encoder_counts": sensor.encoder_counts,
        "velocity": sensor.velocity,
        "velocity_tau": np.asarray(sensor.tau, float).tolist(),
        "torque_limit": None
        if actuator.torque_limit is None
        else np.asarray(actuator.torque_limit, float).tolist(),
        "disturbance": None
        if dist is None
        else {
            "kind": dist.kind,
            "amplitude": np.asarray(dist.amplitude, float).tolist(),
            "frequency": np.asarray(dist.frequency, float).tolist(),
        },
        "blend_time": None if deployment.blend_time is None else float(deployment.blend_time),
    }


def _balance(controller, deployment) -> str:
    sampled = deployment is not None and deployment.sampled
    return "none" if sampled else controller.balance


def _result(metrics: Metrics, ts, keep, sols, system, settle_tol, info) -> MonteCarloResult:
    return MonteCarloResult(
        ts=np.asarray(ts),
        metrics=jax.tree_util.tree_map(np.asarray, metrics),
        trajectory_indices=keep,
        trajectories=sols,
        parameter_names=system.parameter_names,
        settle_tol=float(settle_tol),
        info=info,
    )
