"""Shared-step, batch-last closed-loop solve of many members (one ``diffeqsolve``).

``jax.vmap(phadapt.solve)`` runs one adaptive solve per member: under vmap every member
keeps its own step size, error estimate and accept/reject masks, and the state is laid
out member-first (``[N, n]``), so each state component is a strided column. Here the
batch is one ODE whose state is ``[n, N]`` (batch last: each component contiguous over
the members) and whose step is shared: the step-size controller takes the worst member's
error (`worst_member_rms`), so no member is integrated less accurately than by its own
controller at the same tolerances. Fixed steps (``ConstantStepSize``) work unchanged.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._controllers import AbstractController
from .._custom_types import Array, Float, Scalar
from .._systems import MechanicalSystem
from ._closed_loop import (
    ClosedLoopSolution,
    observe,
    observe_saved,
    solution_from_states,
    vector_field,
)
from ._integrators import integrate
from ._lanes import lane_vmap_or_vmap
from ._options import SolverOptions


def worst_member_rms(scaled_error: Float[Array, "n N"]) -> Scalar:
    """The largest per-member RMS norm of a batch-last scaled error ``[n, N]``.

    Each member's own PID controller would use the RMS over its ``n`` components
    (diffrax's default ``optx.rms_norm``); the shared step keeps the worst one <= 1.
    Members whose error is not finite (their state blew up, or started NaN) are left
    out: they are flagged ``NON_FINITE`` on their own instead of stalling every other
    member's step.
    """
    rms = jnp.sqrt(jnp.mean(scaled_error**2, axis=0))
    return jnp.max(jnp.where(jnp.isfinite(rms), rms, 0.0))


def shared_stepsize_controller(stepsize_controller):
    """`stepsize_controller` with its norm replaced by `worst_member_rms` (PID only)."""
    if isinstance(stepsize_controller, diffrax.PIDController):
        return eqx.tree_at(lambda c: c.norm, stepsize_controller, worst_member_rms)
    if isinstance(stepsize_controller, diffrax.ConstantStepSize | diffrax.StepTo):
        return stepsize_controller
    raise ValueError(
        "The shared-step solve supports diffrax.PIDController, ConstantStepSize and "
        f"StepTo, got {type(stepsize_controller).__name__}."
    )


def _member_vector_field(t, x, theta, system, controller):
    return vector_field(t, x, (system.with_real(theta), controller))


#: The per-member right-hand side on batch-last lanes (`phadapt._lanes`), or vmapped
#: where it uses something `lane_vmap` does not unroll (LAPACK for k > 4, control flow).
_lane_vector_field = lane_vmap_or_vmap(_member_vector_field, (None, -1, -1, None, None))


def _batch_vector_field(t, xs, args):
    """``x' = f(t, x)`` for every member: state and parameters batch last ``[., N]``."""
    system, controller, thetas = args
    return _lane_vector_field(t, xs, thetas, system, controller)


def _member_solution(system, controller, theta, ts, xs, result, num_steps, obs=None):
    """One member's `ClosedLoopSolution` from its states ``xs [t, n]`` (as `solve` builds)."""
    return solution_from_states(
        system.with_real(theta), controller, ts, xs, result, num_steps, obs
    )


def solve_batch(
    system: MechanicalSystem,
    controller: AbstractController,
    x0s: Float[Array, "N n"],
    ts: Float[Array, " t"],
    real_params: Float[Array, "N m"],
    *,
    options: SolverOptions,
) -> ClosedLoopSolution:
    """Solve the closed loops of ``N`` members in one shared-step ``diffeqsolve``: one
    batch-last ODE whose step follows the worst member (``batching="shared-step"`` of
    `monte_carlo`).

    **Arguments:**

    - `system`, `controller`: the closed loop; member ``i`` is the plant
      ``system.with_real(real_params[i])``.
    - `x0s`: ``(N, n)`` flat initial states (`initial_state`).
    - `ts`: the save times.
    - `real_params`: ``(N, m)`` each member's real parameters.
    - `options`: a `SolverOptions` (keyword only; PID, constant or StepTo step sizes).

    **Returns:** a `ClosedLoopSolution` whose fields have the member first, as
    ``jax.vmap(solve)`` gives them. `status` is per member: a failure of the shared solve
    (max steps, step underflow) marks every member, a non-finite state only its own;
    `num_steps` is the shared count of accepted steps.

    **Raises:** `ValueError` for mismatched `x0s` and `real_params` or an unsupported
    step-size controller.
    """
    x0s = jnp.asarray(x0s)
    real_params = jnp.asarray(real_params, x0s.dtype)
    if x0s.ndim != 2 or real_params.ndim != 2 or x0s.shape[0] != real_params.shape[0]:
        raise ValueError(
            "`x0s` must be [N, n] and `real_params` [N, m] with the same N, got "
            f"{x0s.shape} and {real_params.shape}."
        )
    args = (system, controller, real_params.T)
    stepsize_controller = shared_stepsize_controller(options.stepsize_controller)
    # diffrax's own stage loop (not `UnrolledERK`): with no vmap masks it runs as fast
    # and compiles one copy of the right-hand side instead of seven.
    sol = integrate(_batch_vector_field, x0s.T, ts, args, options, stepsize_controller)
    num_steps = jnp.asarray(sol.stats["num_accepted_steps"])
    obs = _batch_observations(system, controller, ts, sol.ys, real_params.T)
    return jax.vmap(
        lambda theta, xs, obs_: _member_solution(
            system, controller, theta, ts, xs, sol.result, num_steps, obs_
        ),
        in_axes=(0, 2, 0),
    )(real_params, sol.ys, obs)


def _member_observation(t, x, theta, system, controller):
    return observe(t, x, system.with_real(theta), controller)


#: `observe` of one (time, member) pair, on lanes (vmap where `lane_vmap` does not apply).
_lane_observation = lane_vmap_or_vmap(_member_observation, (-1, -1, -1, None, None))


def _batch_observations(system, controller, ts, ys, thetas):
    """`observe` at every saved time of every member, ``ys [t, n, N]`` -> leaves
    ``[N, t, ...]``: each member is a lane, and the saved times are observed in groups
    of `OBSERVE_TIMES_PER_STEP` (a loop): all times at once would make every
    intermediate an array over (times x members), out of cache."""
    num_members = ys.shape[-1]

    def at_time(t_and_y):
        t, y = t_and_y
        t = jnp.broadcast_to(t, (num_members,))
        return _lane_observation(t, y, thetas, system, controller)

    obs = observe_saved(lambda t, y: at_time((t, y)), ts, ys)
    return jax.tree.map(lambda leaf: jnp.moveaxis(leaf, -1, 0), obs)
