"""Batch Monte Carlo of the closed loop over initial errors and real parameters.

One member = one closed-loop solve (`phadapt.solve`) of the plant ``system.with_real(theta)``
from ``(q0, p0)`` under a controller that only knows the nominal model. Members are
drawn from ``jax.random.fold_in(key, index)``, solved in chunks by one compiled, vmapped
function whose batch axis is split over the devices (`_engine`), and reduced to
per-member metrics inside the compiled function; full trajectories are kept only for
requested indices.
"""

import threading
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_integer, refuse_beyond_memory
from .._controllers import AbstractController
from .._sim import (
    Deployment,
    SolverOptions,
    check_closed_loop,
    check_deployment,
    check_key,
    check_save_grid,
    own_steps_apply,
    solver_options,
)
from .._sim._batching import (
    BATCHING_NAMES,
    AbstractBatching,
    OwnSteps,
    SharedStep,
    automatic_batching,
    batching_name,
    with_rolled_stages,
)
from .._systems import MechanicalSystem
from ._checkpoint import ChunkStore, fingerprint
from ._engine import MemberProblem, chunk_size, mesh_of, run_chunks
from ._metrics import Metrics
from ._result import MonteCarloResult
from ._samplers import RadialSampler, Sampler, UniformSampler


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
    refuse_beyond_memory(
        int(n) * per_member,
        f"n={n} members, for their results ({per_member} bytes each),",
        "run fewer members (several runs with other seeds)",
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
    batching: AbstractBatching | str | None = None,
    checkpoint_dir=None,
    deployment: Deployment | None = None,
    stop: threading.Event | None = None,
    traced: threading.Event | None = None,
) -> MonteCarloResult:
    """Solve the closed loop of `controller` on `n` randomly drawn plants and initial states
    (see docs/monte_carlo.md for the batching, chunks, devices and determinism).

    **Main arguments:**

    - `system`: any `MechanicalSystem`; its nominal values are what the controller knows,
      each member's plant is ``system.with_real(theta)`` with ``theta`` from the sampler.
    - `controller`: any `AbstractController` (e.g. `AdaptivePH`, `NominalTracking`).
    - `n`: the number of members; member ``i`` is drawn from
      ``jax.random.fold_in(key, i)``, whatever `chunk` and `devices`.
    - `key`: the randomness, a ``jax.random.key`` (``None``: ``jax.random.key(0)``).
    - `sampler`: ``sampler(key, index, system, controller) -> Sample(q0, p0, theta)``;
      default ``UniformSampler()``.

    **Other arguments:**

    - `t1`, `num_save` or `ts`: the horizon from 0 and the grid on which ``||qbar||`` is
      saved (integrals are exact, in-ODE).
    - `settle_tol`: the settling tolerance on ``||qbar||`` [rad].
    - `options`: a `SolverOptions`; default ``solver_options("batch")``.
    - `chunk`: members per compiled call (rounded up to a multiple of the device count).
    - `trajectories`: member indices whose full `ClosedLoopSolution` is kept.
    - `devices`: devices to split each chunk over (default ``jax.devices()``).
    - `progress`: show a tqdm bar over chunks.
    - `batching`: an `OwnSteps`, `Vmapped` or `SharedStep`; ``None`` (default) or
      ``"per-member"``: `automatic_batching`'s choice; ``"shared-step"``: `SharedStep()`.
    - `checkpoint_dir`: a folder where each chunk is saved as it finishes; a later call
      with the same folder and configuration solves only the missing chunks.
    - `deployment`: a `Deployment` (sampled-data control, sensors, actuators); ``None``:
      the continuous loop. Not with `SharedStep`.
    - `stop`, `traced`: ``threading.Event`` objects for runs in threads: once `stop` is
      set, `Stopped` is raised between two chunks; `traced` is set once the first chunk
      is traced and lowered (another thread's trace can then overlap its compile).

    **Returns:** a `MonteCarloResult`; failed members (``status != 0``) are kept with
    their status and left out of its statistics.

    **Raises:** `ValueError` for arguments of the wrong type or out of range (a
    `system`, `controller`, `options`, `sampler`, `key` or `deployment` that is
    not one, a non-positive `n`, `chunk`, `t1` or `settle_tol`, save times that do not
    start at 0 and increase, `trajectories` outside ``[0, n)``), a `batching` that is
    none of the above, `OwnSteps` with options it does not take, or a `deployment` with
    `OwnSteps` or `SharedStep`.
    """
    start = time.perf_counter()
    try:
        if ts is None:
            check_save_grid(0.0, t1, num_save)
            ts = np.linspace(0.0, float(t1), int(num_save))
        else:
            ts = as_numbers(ts, message=f"`ts` must be an array of times, got {ts!r}.")
        check_inputs(system, controller, n, chunk, ts, settle_tol)
        check_memory(system, n, ts.shape[0])
        if isinstance(batching, str) and batching not in BATCHING_NAMES:
            raise ValueError(
                f'`batching` must be "per-member" or "shared-step", got {batching!r}.'
            )
        sampler = UniformSampler() if sampler is None else sampler
        check_batch_arguments(sampler, n, key, trajectories)
        key = jax.random.key(0) if key is None else key
        options = solver_options("batch") if options is None else options
        if not isinstance(options, SolverOptions):
            raise ValueError(
                f"`options` must be a SolverOptions, got {type(options).__name__}."
            )
        deployment = check_deployment(deployment, ts, system)
        batching = _batching(batching, options, deployment, n, ts)
        mesh = mesh_of(devices)
        size = chunk_size(chunk, n, mesh.size)
        problem = MemberProblem(
            system,
            controller,
            sampler,
            key,
            jnp.asarray(ts),
            options,
            jnp.asarray(settle_tol),
            deployment,
        )
        keep = np.asarray(sorted(set(int(i) for i in trajectories)), dtype=np.int64)
        if keep.size and (keep.min() < 0 or keep.max() >= n):
            raise ValueError(
                f"`trajectories` indices must lie in [0, {n}), got {keep.tolist()}."
            )
        store = saved = None
        if checkpoint_dir is not None:
            args = (
                system,
                controller,
                sampler,
                key,
                problem.ts,
                options,
                problem.settle_tol,
                deployment,
            )
            config = fingerprint(args, n, size, mesh.size, repr(batching))
            dims = {"k": system.dof, "m": system.num_parameters, "t": ts.shape[0]}
            store = ChunkStore(checkpoint_dir, config, dims)
            saved = store.load()
        metrics = run_chunks(
            problem,
            np.arange(n),
            chunk=size,
            mesh=mesh,
            batching=batching,
            progress=progress,
            saved=saved,
            on_chunk=None if store is None else store.save,
            stop=stop,
            traced=traced,
        )
        wall = time.perf_counter() - start
        sols = None
        if keep.size:
            # A few members: their solve's compile outweighs what unrolled stages save.
            _, sols = run_chunks(
                problem,
                keep,
                chunk=chunk_size(keep.size, keep.size, mesh.size),
                mesh=mesh,
                batching=with_rolled_stages(batching),
                full=True,
                stop=stop,
            )
        info = {
            "n": int(n),
            "controller": type(controller).__name__,
            "chunk": int(size),
            "devices": int(mesh.size),
            "batching": batching_name(batching),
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
    finally:
        if traced is not None:  # also where this failed before any trace
            traced.set()


def _batching(batching, options, deployment, n, ts) -> AbstractBatching:
    """`monte_carlo`'s `batching` as a strategy object, checked against the run."""
    if batching is None or batching == "per-member":
        return automatic_batching(options, deployment, n, float(ts[-1] - ts[0]))
    if batching == "shared-step":
        batching = SharedStep()
    if not isinstance(batching, AbstractBatching):
        names = " or ".join(f'"{name}"' for name in BATCHING_NAMES)
        raise ValueError(
            f"`batching` must be OwnSteps(), Vmapped(), SharedStep(), {names} or None, got "
            f"{batching!r}."
        )
    if isinstance(batching, OwnSteps | SharedStep) and deployment is not None:
        raise ValueError(
            f'A `deployment` needs batching="per-member" or Vmapped(), got {batching!r}.'
        )
    if isinstance(batching, OwnSteps) and not own_steps_apply(options):
        raise ValueError(
            "OwnSteps needs an explicit Runge-Kutta solver, a PIDController without dtmin "
            "or dtmax, and a first step dt0 (own_steps_apply); use Vmapped() otherwise."
        )
    return batching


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
