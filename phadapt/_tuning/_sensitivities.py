"""Forward sensitivities of the tuning cost: the closed loop integrated together with its
derivatives in the tuned numbers, under one error control.

``S_i = dx/dg_i`` obeys ``S_i' = (df/dx) S_i + df/dg_i`` (one Jacobian-vector product of
the right-hand side per tuned number ``g_i``). Integrated as states of one ODE, the step
size controller keeps the sensitivities as accurate as the state. Differentiating the
adaptive solve itself (``jax.jvp`` or reverse mode through it) differentiates the steps
chosen for the state alone: where those sit at the stability limit of the explicit solver
(an arm's stiff wrist joints at loose tolerance), the frozen-step derivative can be off
by orders of magnitude while the cost itself is smooth.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from .._sim import StateLayout, integrate, rates_and_input, status_code


def member_cost_with_tangents(system, controller, x0, theta, flat, unravel, cost, options):
    """``(MemberCost, dJ_i/dflat)`` of one member (`TuningCost`), by forward
    sensitivities (module docstring). `flat` and `unravel` are the tuned numbers and
    their map back to gain parameters; `options` integrate state and sensitivities
    together (a PID controller at its rtol, atol; or constant steps), from its `dt0`
    within its `max_steps`."""
    from ._batch_cost import MemberCost, desired_torque, effort_terms

    plant = system.with_real(theta)
    layout = StateLayout(system.dof, controller.num_adaptive_states(system))
    n, count = layout.size, flat.shape[0]
    basis = jnp.eye(count, dtype=flat.dtype)

    def closed_loop(g):
        return eqx.tree_at(lambda c: c.gains, controller, unravel(g).to_gains())

    def field(t, state, args):
        del args
        x, tangents = state[:n], state[n:].reshape(count, n)

        def f(x_, g):
            return rates_and_input(t, x_, plant, closed_loop(g))[0]

        def along(s, e):
            return jax.jvp(f, (x, flat), (s, e))

        xdot, sdot = jax.vmap(along, out_axes=(None, 0))(tangents, basis)
        return jnp.concatenate([xdot, sdot.reshape(-1)])

    ts = cost.save_times(None)
    state0 = jnp.concatenate([x0, jnp.zeros(count * n, x0.dtype)])
    sol = integrate(field, state0, ts, None, options)
    xs, tangents = sol.ys[:, :n], sol.ys[:, n:].reshape(ts.shape[0], count, n)
    status = status_code(sol.result, sol.ys)
    integrals = jax.vmap(lambda x: layout.split(x)[3])(xs)
    d_integrals = jax.vmap(jax.vmap(lambda x: layout.split(x)[3]))(tangents)
    tracking = integrals[-1, 0] / cost.horizon
    d_tracking = d_integrals[-1, :, 0] / cost.horizon
    if cost.torque_limits is None:
        effort = integrals[-1, 2] / cost.horizon
        d_effort = d_integrals[-1, :, 2] / cost.horizon
        zero = jnp.zeros_like(effort)
        total = tracking + cost.control_weight * effort
        d_total = d_tracking + cost.control_weight * d_effort
        part = MemberCost(
            total, tracking, effort, zero, jnp.full_like(effort, jnp.nan), zero, status
        )
        return part, d_total

    def inputs(x, s, t):
        def u_of(x_, g):
            return rates_and_input(t, x_, plant, closed_loop(g))[1]

        def along(s_, e):
            return jax.jvp(u_of, (x, flat), (s_, e))

        return jax.vmap(along, out_axes=(None, 0))(s, basis)

    u, du = jax.vmap(inputs)(xs, tangents, ts)  # (t, k), (t, count, k)

    u_ref = desired_torque(plant, controller, ts)

    def rest(u_):
        effort, penalty, peak = effort_terms(u_, u_ref, ts, cost)
        return cost.control_weight * effort + cost.limit_weight * penalty, (
            effort,
            penalty,
            peak,
        )

    def along_u(d):
        return jax.jvp(rest, (u,), (d,), has_aux=True)

    value, d_rest, (effort, penalty, peak) = jax.vmap(along_u, out_axes=(None, 0, None))(
        jnp.moveaxis(du, 1, 0)
    )
    total = tracking + value
    part = MemberCost(total, tracking, effort, penalty, peak, jnp.zeros_like(total), status)
    return part, d_tracking + d_rest
