"""Solving the closed loop: `solve` (pure, for vmap and grad), `solve_on_lanes` (its
batched twin) and `simulate` (one trajectory, validated inputs, compiled once)."""

import inspect
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_concrete, is_integer, warn_if_float32
from .._compile import host_checked_jit
from .._controllers import AbstractController
from .._custom_types import Array, Float, ScalarLike
from .._systems import MechanicalSystem
from ._closed_loop import (
    ClosedLoopSolution,
    Status,
    _layout,
    check_closed_loop,
    initial_state,
    observe_and_check,
    observe_saved,
    solution_from_states,
    vector_field,
)
from ._integrators import integrate
from ._lanes import lane_batched
from ._options import SolverOptions, solver_options
from ._sampled import Deployment, initialized, solve_sampled


def solve(
    system: MechanicalSystem,
    controller: AbstractController,
    x0: Float[Array, " n"],
    ts: Float[Array, " t"],
    *,
    options: SolverOptions,
) -> ClosedLoopSolution:
    """Solve the closed loop of `system` (the plant, real parameters) and `controller`
    from the flat state `x0` and save at `ts`.

    Pure and traceable: ``jax.vmap``, ``jax.grad`` and ``jax.jvp`` work through it. Failures
    of the solve are reported in the solution's `status`, never raised.

    **Arguments:**

    - `system`, `controller`: the closed loop.
    - `x0`: the flat initial state of `initial_state`.
    - `ts`: the save times (strictly increasing; the solve starts at ``ts[0]``).
    - `options`: a `SolverOptions` (keyword only).

    **Returns:** a `ClosedLoopSolution`.

    **Raises:** `ValueError` for inputs that do not fit (checked when traced, and the
    order of `ts` when it is concrete): a controller built for a system of other sizes,
    `x0` of the wrong shape, `ts` not a non-empty 1-D array or not increasing, `options`
    not a `SolverOptions`.
    """
    return _solve(
        system, controller, x0, ts, options, vector_field, observe_and_check, False, 1
    )


#: The right-hand side and the observation evaluated on batch-last lanes when vmapped
#: over members (`phadapt._sim._lanes.lane_batched`).
_lane_vector_field = lane_batched(vector_field, per_member=(0,))
_lane_observe = lane_batched(observe_and_check)


def solve_on_lanes(
    system,
    controller,
    x0,
    ts,
    *,
    options: SolverOptions,
    unroll_stages: bool = True,
    observed_members: int = 1,
) -> ClosedLoopSolution:
    """`solve`, for batches that are vmapped over members (Monte Carlo, comparisons,
    tuning): equal to it, but under ``jax.vmap`` the right-hand side and the
    observations run on batch-last lanes, elementwise over the members. Reverse mode works
    (on lanes too); forward mode (``jax.jvp``) through it does not: use `solve` for that.

    **Arguments:** as `solve`, and

    - `unroll_stages`: unroll the solver's stages (`UnrolledERK`): the vmapped solve
      runs faster but compiles a copy of the right-hand side per stage, which pays for
      long runs, not for a program compiled to run once.
    - `observed_members`: how many members a vmap around this solve observes together
      (`observe_saved` groups its saved times by it).

    **Returns:** a `ClosedLoopSolution`.

    **Raises:** `ValueError` as `solve`.
    """
    return _solve(
        system,
        controller,
        x0,
        ts,
        options,
        _lane_vector_field,
        _lane_observe,
        unroll_stages,
        observed_members,
    )


def _check_solve_inputs(system, controller, x0, ts, options) -> None:
    """`solve`'s inputs: types and shapes (static, so also under a trace), and the order
    of concrete save times (diffrax's own check fails deep inside the compiled solve)."""
    check_closed_loop(system, controller)
    if not isinstance(options, SolverOptions):
        raise ValueError(f"`options` must be a SolverOptions, got {type(options).__name__}.")
    size = _layout(system, controller).size
    if np.shape(x0) != (size,):
        raise ValueError(
            f"`x0` must be the flat state of `initial_state`, shape ({size},), got "
            f"{np.shape(x0)}."
        )
    if np.ndim(ts) != 1 or np.shape(ts)[0] < 1:
        raise ValueError(f"`ts` must be a non-empty 1-D array of times, got {np.shape(ts)}.")
    if is_concrete(ts) and not np.all(np.diff(np.asarray(ts)) > 0):
        raise ValueError(f"`ts` must be strictly increasing, got {np.asarray(ts)}.")


def _solve(
    system, controller, x0, ts, options: SolverOptions, field, observation, unroll, members
):
    _check_solve_inputs(system, controller, x0, ts, options)
    sol = integrate(field, x0, ts, (system, controller), options, unroll=unroll)
    # A NaN or inf rate at the start makes diffrax reject every step and report
    # max_steps_reached after 0 steps; name the real cause. The start is observed in
    # the padding of the saved times' last group, with no extra copy of the field.
    (obs, _), (_, rate0_finite) = observe_saved(
        lambda t, x: observation(t, x, system, controller),
        ts,
        sol.ys,
        (ts[0], x0),
        observed_members=members,
    )
    out = solution_from_states(
        system, controller, ts, sol.ys, sol.result, sol.stats["num_accepted_steps"], obs
    )
    start_finite = jnp.all(jnp.isfinite(x0)) & rate0_finite
    status = jnp.where(start_finite, out.status, Status.NON_FINITE).astype(out.status.dtype)
    return eqx.tree_at(lambda s: s.status, out, status)


def solve_deployed(
    system,
    controller,
    x0,
    ts,
    *,
    options: SolverOptions,
    deployment,
    key,
    lanes=False,
    unroll_stages: bool = True,
    observed_members: int = 1,
) -> ClosedLoopSolution:
    """`solve` (or `solve_on_lanes` with ``lanes=True``, `unroll_stages` and
    `observed_members` as there) under a `Deployment` (``None``: the continuous loop):
    trajectory initialization from `x0` if asked, then the sampled-data loop
    (`solve_sampled`, on the deployment's grid) or the continuous one. Pure and
    traceable."""

    def continuous(controller_):
        if not lanes:
            return solve(system, controller_, x0, ts, options=options)
        return solve_on_lanes(
            system,
            controller_,
            x0,
            ts,
            options=options,
            unroll_stages=unroll_stages,
            observed_members=observed_members,
        )

    if deployment is None:
        return continuous(controller)
    controller = initialized(controller, system, x0, deployment.blend_time)
    if deployment.sampled:
        return solve_sampled(
            system, controller, x0, ts, deployment=deployment, key=key, lanes=lanes
        )
    return continuous(controller)


def check_deployment(deployment, ts, system=None):
    """`deployment` on the grid of the concrete save times `ts` (or None); with `system`,
    its per-joint amplitudes (noise, torque limits, disturbance) checked against the
    system's joints."""
    if deployment is None:
        return None
    if not isinstance(deployment, Deployment):
        raise ValueError(f"`deployment` must be a Deployment, got {type(deployment).__name__}.")
    if system is not None:
        deployment.check_joints(system.dof)
    return deployment.on_grid(ts)


def check_save_grid(t0, t1, num_save) -> None:
    """Refuse save times ``linspace(t0, t1, num_save)`` that are not a grid: `num_save` not
    an integer >= 2, `t0` or `t1` not a finite number, or ``t1 <= t0`` (concrete values
    only)."""
    if not (is_integer(num_save) and num_save >= 2):
        raise ValueError(f"`num_save` must be an integer >= 2, got {num_save!r}.")
    for name, value in (("t0", t0), ("t1", t1)):
        if not is_concrete(value):
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"`{name}` must be a number [s], got {value!r}.") from None
        if not math.isfinite(number):
            raise ValueError(f"`{name}` must be finite, got {number}.")
    if is_concrete(t0, t1) and not float(t1) > float(t0):
        raise ValueError(f"`t1` must be after the start t0={float(t0)}, got t1={float(t1)}.")


def check_key(key) -> None:
    """Refuse a `key` that is not a JAX random key (``jax.random.key`` or the raw
    ``jax.random.PRNGKey``); None passes (the caller's default)."""
    if key is None:
        return
    dtype, shape = getattr(key, "dtype", None), getattr(key, "shape", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    raw = dtype == np.uint32 and shape is not None and len(shape) == 1
    if not (typed or raw):
        raise ValueError(f"`key` must be a jax.random.key, got {key!r}.")


# Trace counting lets the tests prove that new gains or states do not recompile.
_traced_solve = eqx.debug.assert_max_traces(solve_deployed, max_traces=None)
_solve_jit = host_checked_jit(_traced_solve)


def simulate(
    system: MechanicalSystem,
    controller: AbstractController,
    *,
    q0=None,
    p0=None,
    zhat0=None,
    t0: ScalarLike = 0.0,
    t1: ScalarLike = 40.0,
    ts=None,
    num_save: int = 801,
    options: SolverOptions | None = None,
    deployment: Deployment | None = None,
    key=None,
    throw: bool = True,
) -> ClosedLoopSolution:
    """Simulate the closed loop of `system` (the plant, with its real parameters) and
    `controller` from ``(q0, p0, zhat0)``.

    The solve is jit-compiled once per system, controller type, solver and `num_save`: new
    gains, parameters, initial states or horizons reuse the compiled code. With
    ``jax_enable_x64`` off it warns that the certificates hold only to float32 precision.

    **Main arguments:**

    - `system`: the plant, a `MechanicalSystem` (its `real` parameters drive it).
    - `controller`: any `AbstractController` built for that system.
    - `q0`, `p0`, `zhat0`: the initial position, momentum and estimate error (zeros by
      default).

    **Other arguments:**

    - `t0`, `t1`, `num_save` or `ts`: save at `ts`, or at `num_save` equally spaced times
      on ``[t0, t1]``.
    - `options`: a `SolverOptions`; default ``solver_options("simulate")`` (Tsit5 + PID at
      rtol 1e-8, atol 1e-10).
    - `deployment`: a `Deployment` (sampled-data control, sensors, actuators, trajectory
      initialization); ``None``: the paper's continuous loop. Its save times must be a
      whole number of samples apart.
    - `key`: a ``jax.random.key`` for the deployment's sensor noise and noise
      disturbance (default ``jax.random.key(0)``).
    - `throw`: raise on a failed solve (default) or return it with its `status` set.

    **Returns:** a `ClosedLoopSolution`.

    **Raises:** `ValueError` for inputs of the wrong type or shape or with NaN (a
    controller built for a system of other sizes, `num_save` not an integer >= 2, ``t1 <=
    t0``, `ts` not increasing, a `key` that is not a ``jax.random.key``, a `deployment`
    whose per-joint values do not fit the system, `throw` not a bool), `RuntimeError` for
    a failed solve when ``throw=True``.
    """
    _check_throw(throw)
    warn_if_float32("phadapt.simulate")
    x0, ts, options, deployment, key = _simulate_inputs(
        system, controller, q0, p0, zhat0, t0, t1, ts, num_save, options, deployment, key
    )
    sol = _solve_jit(
        system, controller, x0, ts, options=options, deployment=deployment, key=key
    )
    if throw:
        _raise_if_failed(sol)
    return sol


#: `simulate`'s parameters and defaults, which `simulate_each` takes as well.
_SIMULATE_SIGNATURE = inspect.signature(simulate)


def _check_throw(throw) -> None:
    if not isinstance(throw, bool | np.bool_):
        raise ValueError(f"`throw` must be True or False, got {throw!r}.")


def _simulate_inputs(
    system, controller, q0, p0, zhat0, t0, t1, ts, num_save, options, deployment, key
):
    """`simulate`'s inputs checked and completed: ``(x0, ts, options, deployment, key)``."""
    x0 = initial_state(system, controller, q0, p0, zhat0)
    if ts is None:
        check_save_grid(t0, t1, num_save)
        ts = jnp.linspace(t0, t1, int(num_save))
    ts = as_numbers(
        ts, x0.dtype, message=f"`ts` must be an array of times, got {ts!r}.", xp=jnp
    )
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise ValueError(f"`ts` must be a 1-D array of at least 2 times, got {ts.shape}.")
    if is_concrete(ts) and not bool(jnp.all(jnp.diff(ts) > 0)):
        raise ValueError("`ts` must be strictly increasing (and t1 > t0).")
    options = solver_options("simulate") if options is None else options
    if not isinstance(options, SolverOptions):
        raise ValueError(f"`options` must be a SolverOptions, got {type(options).__name__}.")
    deployment = check_deployment(deployment, ts, system)
    check_key(key)
    key = jax.random.key(0) if key is None else key
    return x0, ts, options, deployment, key


def _raise_if_failed(sol) -> None:
    if is_concrete(sol.status) and int(sol.status) != Status.SUCCESS:
        status = Status(int(sol.status))
        raise RuntimeError(
            f"The closed-loop solve failed: {status.name} after {int(sol.num_steps)} "
            f"steps: {status.advice()}. Pass throw=False to get the partial solution."
        )


def _solve_each(system, controllers, x0s, ts, *, options, deployment, key):
    return tuple(
        solve_deployed(system, c, x0, ts, options=options, deployment=deployment, key=key)
        for c, x0 in zip(controllers, x0s, strict=True)
    )


_solve_each_jit = host_checked_jit(_solve_each)


def simulate_each(
    system: MechanicalSystem,
    controllers: Sequence[AbstractController],
    *,
    compile_once: bool = False,
    **keywords,
) -> tuple[ClosedLoopSolution, ...]:
    """`simulate` of each of `controllers` on `system` from the same initial state, the
    solves compiled together as one program (one compile for all the laws, as
    `phadapt reproduce` runs the nominal (30) and adaptive (33)-(34) laws).

    **Arguments:** `controllers`, a non-empty sequence of controllers built for `system`
    (each starts with a zero estimate error, so no `zhat0`); `keywords`, those of
    `simulate` with its defaults; and `compile_once`: compile the program for one
    evaluation (LLVM unoptimised), for a script that runs it once, where the compile is
    most of the cost (the numbers agree to rounding).

    **Returns:** one `ClosedLoopSolution` per controller, in order.

    **Raises:** as `simulate`; `ValueError` for an empty `controllers`; `TypeError` for a
    keyword `simulate` does not take, or `zhat0`.
    """
    if "zhat0" in keywords:
        raise TypeError("simulate_each() takes no `zhat0`: each law starts with zhat = 0.")
    try:
        given = _SIMULATE_SIGNATURE.bind(system, None, **keywords)  # each controller in turn
    except TypeError as error:
        raise TypeError(f"simulate_each() {error}") from None
    given.apply_defaults()
    arguments = given.arguments
    throw = arguments.pop("throw")
    _check_throw(throw)
    controllers = tuple(controllers)
    if not controllers:
        raise ValueError("`controllers` must hold at least one controller.")
    warn_if_float32("phadapt.simulate_each")
    inputs = [_simulate_inputs(**(arguments | {"controller": c})) for c in controllers]
    _, ts, options, deployment, key = inputs[0]
    x0s = tuple(x0 for x0, *_ in inputs)
    solve_each = _solve_each_jit.one_shot if compile_once else _solve_each_jit
    sols = solve_each(
        system, controllers, x0s, ts, options=options, deployment=deployment, key=key
    )
    if throw:
        for sol in sols:
            _raise_if_failed(sol)
    return sols
