"""Per-member adaptive steps, taken together on batch-last lanes (a loop, no vmap).

``jax.vmap(phadapt.solve)`` gives every member its own step size, but under vmap
diffrax's loop bookkeeping (step-size control, accept/reject, the saving loop) runs
member-first with masks on every carried value, and costs more than the closed loop's
right-hand side (benchmarks/README.md). `solve_own_steps` takes the same steps as that
vmapped solve: the solver's own ``step`` on a batch-last state ``[n, N]`` with a time
per member, the step-size controller's own ``adapt_step_size`` vmapped over the members
(so each member's error norm, acceptance and next step are its own), and the solver's
own dense output at the save times each member's step crosses. Only the loop around
them is written here: members that are done stop changing, and the loop ends when the
last one is; a device's share runs as groups of members (`MEMBERS_PER_LOOP`), one loop
after another. Results equal the vmapped solve's to rounding.
"""

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from diffrax._term import WrapTerm

from .._custom_types import Array
from ._closed_loop import ClosedLoopSolution
from ._lanes import lane_vmap, lane_vmap_or_vmap
from ._options import SolverOptions
from ._shared_step import _batch_observations, _member_solution, _member_vector_field


def own_steps_apply(options: SolverOptions) -> bool:
    """Whether `solve_own_steps` takes `options`: an explicit Runge-Kutta solver with
    dense output, a ``PIDController`` without step-time clipping, and a given first step
    (the vmapped solve's initial step-size probe is not written here)."""
    controller = options.stepsize_controller
    return (
        isinstance(options.solver, diffrax.AbstractERK)
        and type(controller) is diffrax.PIDController
        and controller.dtmin is None
        and controller.dtmax is None
        and options.dt0 is not None
    )


#: The right-hand side of every member at its own time: time, state and parameters on
#: batch-last lanes (`phadapt._lanes`). Raises `NotLaneable` while tracing where lanes
#: do not apply: there the vmapped solve is as fast (a vmapped right-hand side under this
#: loop needs its output moved batch-last at every stage; benchmarks/README.md).
_lane_vector_field = lane_vmap(_member_vector_field, (-1, -1, -1, None, None))


def _field(t, xs, args):
    system, controller, thetas = args
    return _lane_vector_field(t, xs, thetas, system, controller)


class _Loop(eqx.Module):
    """The loop's carry: each member's step ``[tprev, tnext]``, state, solver and
    controller states, counts and save buffer, batch last."""

    tprev: Array  # [N]
    tnext: Array  # [N]
    y: Array  # [n, N]
    solver_state: object
    controller_state: object
    num_accepted: Array  # [N]
    save_index: Array  # [N]
    stuck: Array  # [N]
    ys: Array  # [t, n, N]
    iteration: Array  # [] steps tried by the longest-running member


def _member_interpolation(interpolation_cls):
    """Each member's dense output (the solver's own) at its own time ``t``, on batch-last
    lanes: vmapped, its small dot products would be a batched matrix product."""

    def evaluate(t0, t1, dense_info, t):
        return interpolation_cls(t0=t0, t1=t1, **dense_info).evaluate(t)

    return lane_vmap_or_vmap(evaluate, (-1, -1, -1, -1))


#: Members per loop: a device's share of a chunk runs its members in groups of this many,
#: one group after another (`lax.map`). A group's working set (its stages, state and
#: save buffer rows) stays in cache, and each group waits only for its own slowest
#: member (benchmarks/NOTES.md, "Own steps").
MEMBERS_PER_LOOP = 256


def solve_own_steps(
    system, controller, x0s, ts, real_params, *, options, members_per_loop=MEMBERS_PER_LOOP
) -> ClosedLoopSolution:
    """Solve the closed loops of ``N`` members, each with its own adaptive steps, in
    batch-last loops of up to `members_per_loop` members, one loop after another: the
    steps of ``jax.vmap(solve)`` over the members, to rounding.

    **Arguments:** as `solve_batch`, and `members_per_loop`; `options` must pass
    `own_steps_apply`.

    **Returns:** a `ClosedLoopSolution` whose fields have the member first; `status` and
    `num_steps` (accepted steps) are each member's own.
    """
    if not own_steps_apply(options):
        raise ValueError(
            "solve_own_steps needs an explicit Runge-Kutta solver, a PIDController without "
            "dtmin or dtmax, and a first step dt0 (see own_steps_apply)."
        )
    x0s = jnp.asarray(x0s)
    real_params = jnp.asarray(real_params, x0s.dtype)
    num_members = x0s.shape[0]
    group = min(int(members_per_loop), num_members)
    count = -(-num_members // group)
    if count == 1:
        return _solve_loop(system, controller, x0s, ts, real_params, options)
    # Padded with copies of the first member, which never outlast a group's slowest.
    pad = count * group - num_members
    x0s, real_params = (
        jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad, *a.shape[1:]))])
        for a in (x0s, real_params)
    )
    sols = jax.lax.map(
        lambda pair: _solve_loop(system, controller, pair[0], ts, pair[1], options),
        (x0s.reshape(count, group, -1), real_params.reshape(count, group, -1)),
    )
    return jax.tree.map(
        lambda leaf: leaf.reshape(count * group, *leaf.shape[2:])[:num_members], sols
    )


def _solve_loop(system, controller, x0s, ts, real_params, options) -> ClosedLoopSolution:
    """`solve_own_steps` of the members ``x0s`` in one loop."""
    solver, pid = options.solver, options.stepsize_controller
    if isinstance(solver, diffrax.AbstractRungeKutta) and solver.scan_kind is None:
        # Forward only: the stage loop needs no checkpoints (nor their closure conversion).
        solver = eqx.tree_at(lambda s: s.scan_kind, solver, "lax", is_leaf=lambda x: x is None)
    num_members, size = x0s.shape
    dtype = x0s.dtype
    args = (system, controller, real_params.T)
    terms = diffrax.ODETerm(_field)
    error_order = solver.error_order(terms)
    t0, t1 = ts[0], ts[-1]
    # As diffeqsolve, a step within 100 ulp of t1 ends at t1; in a loop, where unrolled
    # the 100 `nextafter` of one scalar were ~1500 instructions of the compiled chunk.
    t1_clip_floor = jax.lax.fori_loop(0, 100, lambda _, t: eqxi.prevbefore(t), t1)

    y0 = x0s.T
    tprev = jnp.full((num_members,), t0, dtype)
    tnext, controller_state = pid.init(
        terms, t0, t1, x0s[0], options.dt0, args, solver.func, error_order
    )
    tnext = jnp.full((num_members,), jnp.minimum(tnext, t1), dtype)
    controller_state = jax.tree.map(
        lambda leaf: jnp.full((num_members,), leaf), controller_state
    )
    # As in `diffeqsolve`, whose wrapped ODE term gives an FSAL solver zeros for its
    # first stage without tracing the right-hand side (for lanes, a whole unrolling).
    solver_state = solver.init(WrapTerm(terms, 1), tprev, tnext, y0, args)
    if solver_state is not None:
        first_step, f0 = solver_state
        solver_state = (jnp.full((num_members,), first_step), f0)
    interpolate = _member_interpolation(solver.interpolation_cls)
    adapt = jax.vmap(
        lambda tp, tn, y, y1, err, state: pid.adapt_step_size(
            tp, tn, y, y1, None, err, error_order, state
        ),
        in_axes=(0, 0, -1, -1, -1, 0),
    )
    members = jnp.arange(num_members)
    num_saves = ts.shape[0]

    # Without dtmin the controller never fails a step, so a member is done once it
    # reaches t1; one still short of it after `max_steps` steps failed. A member whose
    # rate at its accepted state is not finite can never step again (under vmap it would
    # reject steps until `max_steps`, holding up every other member): it stops there,
    # its unsaved times stay inf, and it is flagged NON_FINITE.
    def active(loop):
        return (loop.tprev < t1) & ~loop.stuck

    def cond(loop):
        return jnp.any(active(loop)) & (loop.iteration < options.max_steps)

    def body(loop):
        going = active(loop)
        y1, y_error, dense_info, new_solver_state, _ = solver.step(
            terms, loop.tprev, loop.tnext, loop.y, args, loop.solver_state, False
        )
        y_error = jnp.where(jnp.isnan(y_error), jnp.inf, y_error)
        keep, tprev, tnext, _, controller_state, _ = adapt(
            loop.tprev, loop.tnext, loop.y, y1, y_error, loop.controller_state
        )
        tprev = jnp.minimum(tprev, t1)
        clip = tnext > t1_clip_floor
        tnext = jnp.where(clip, jnp.where(keep, t1, tprev + 0.5 * (t1 - tprev)), tnext)
        accept = going & keep
        rate_finite = jnp.all(jnp.isfinite(dense_info["k"][0]), axis=0)

        def save_cond(state):
            index, _ = state
            pending = accept & (index < num_saves)
            return jnp.any(pending & (ts[jnp.minimum(index, num_saves - 1)] <= loop.tnext))

        def save_body(state):
            index, ys = state
            t_save = ts[jnp.minimum(index, num_saves - 1)]
            pending = accept & (index < num_saves) & (t_save <= loop.tnext)
            y_save = interpolate(loop.tprev, loop.tnext, dense_info, t_save)
            rows = jnp.where(pending, index, num_saves)  # out of bounds: dropped
            ys = ys.at[rows, :, members].set(y_save.T, mode="drop")
            return index + pending.astype(index.dtype), ys

        save_index, ys = jax.lax.while_loop(save_cond, save_body, (loop.save_index, loop.ys))

        def pick(new, old):
            return jnp.where(going, new, old)

        def pick_accepted(new, old):
            return jnp.where(accept, new, old)

        return _Loop(
            tprev=pick(tprev, loop.tprev),
            tnext=pick(tnext, loop.tnext),
            y=pick_accepted(y1, loop.y),
            solver_state=jax.tree.map(pick_accepted, new_solver_state, loop.solver_state),
            controller_state=jax.tree.map(pick, controller_state, loop.controller_state),
            num_accepted=loop.num_accepted + accept.astype(jnp.int32),
            save_index=save_index,
            stuck=loop.stuck | (going & ~rate_finite),
            ys=ys,
            iteration=loop.iteration + 1,
        )

    zero = jnp.zeros((num_members,), jnp.int32)
    # Before the first step: nothing accepted or saved, no member stuck, the buffer inf.
    loop = _Loop(
        tprev,
        tnext,
        y0,
        solver_state,
        controller_state,
        num_accepted=zero,
        save_index=zero,
        stuck=jnp.zeros((num_members,), bool),
        ys=jnp.full((num_saves, size, num_members), jnp.inf, dtype),
        iteration=jnp.zeros((), jnp.int32),
    )
    loop = jax.lax.while_loop(cond, body, loop)
    result = jax.vmap(
        lambda short: diffrax.RESULTS.where(
            short, diffrax.RESULTS.max_steps_reached, diffrax.RESULTS.successful
        )
    )(active(loop))
    obs = _batch_observations(system, controller, ts, loop.ys, real_params.T)
    return jax.vmap(
        lambda theta, xs, res, steps, obs_: _member_solution(
            system, controller, theta, ts, xs, res, steps, obs_
        ),
        in_axes=(0, 2, 0, 0, 0),
    )(real_params, loop.ys, result, loop.num_accepted, obs)
