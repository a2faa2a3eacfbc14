"""What each member of a tuning batch costs, the batch cost J and its gradient through
the solve (forward or reverse mode)."""

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._batch import solve_member
from .._compile import host_checked_jit
from .._custom_types import Array, Float
from .._sim import Actuator, Deployment, SolverOptions
from .._systems import MechanicalSystem, inverse_dynamics
from ._cost import TuningCost
from ._members import as_members
from ._options import tuning_options, with_adjoint
from ._parameters import AbstractGainParameters, flat_parameters


def training_deployment(deployment: Deployment | None) -> Deployment | None:
    """The deployment a training solve runs: without the actuator's torque limit, since a
    clipped torque has no gradient; the cost's limit penalty stands in for it."""
    if deployment is None or deployment.actuator.torque_limit is None:
        return deployment
    actuator = Actuator(disturbance=deployment.actuator.disturbance)
    return eqx.tree_at(lambda d: d.actuator, deployment, actuator)


class MemberCost(eqx.Module):
    """One member's cost and its parts (`TuningCost`)."""

    total: Float[Array, ""]
    tracking: Float[Array, ""]
    effort: Float[Array, ""]
    penalty: Float[Array, ""]
    peak_torque_ratio: Float[Array, ""]
    saturation: Float[Array, ""]
    status: Array


def _trapezoid_mean(values, ts):
    return jnp.sum(0.5 * (values[1:] + values[:-1]) * jnp.diff(ts)) / (ts[-1] - ts[0])


def desired_torque(plant, controller, ts):
    """``u_ref`` at `ts`: the torque the desired motion needs under the plant's real model
    (`inverse_dynamics` at ``q_d, q_d', q_d''``), which no gain changes."""

    def needed(t):
        qd, qd1, qd2 = controller.trajectory.derivatives(t)
        return inverse_dynamics(plant, plant.real, qd, qd1, qd2)

    return jax.vmap(needed)(ts)


def effort_terms(u, u_ref, ts, cost: TuningCost):
    """``(E, P, peak |u_j| / tau_j)`` of inputs `u` saved at `ts` against the torque the
    desired motion needs, `u_ref` (`TuningCost`, with its torque limits)."""
    limits = jnp.asarray(cost.torque_limits, u.dtype)
    ratio = u / limits
    effort = _trapezoid_mean(jnp.sum(((u - u_ref) / limits) ** 2, axis=1), ts)
    excess = jnp.maximum(jnp.abs(ratio) - 1.0, 0.0)
    penalty = _trapezoid_mean(jnp.sum(excess**2, axis=1), ts)
    return effort, penalty, jnp.max(jnp.abs(ratio))


def member_cost(system, controller, x0, theta, key, cost, options, deployment, lanes):
    """`MemberCost` of one member: its closed loop solved on the cost's grid."""
    ts = cost.save_times(deployment)
    # A deployed loop is not solved on lanes: lane_batched's reverse mode takes one output
    # array only.
    on_lanes = lanes and deployment is None
    sol = solve_member(
        system, controller, x0, theta, ts, options, deployment, key, lanes=on_lanes
    )
    tracking = sol.ise[-1] / cost.horizon
    if cost.torque_limits is None:
        effort = sol.control_effort[-1] / cost.horizon
        penalty = jnp.zeros_like(effort)
        peak = jnp.full_like(effort, jnp.nan)
    else:
        plant = system.with_real(theta)
        u_ref = jax.lax.stop_gradient(desired_torque(plant, controller, ts))
        effort, penalty, peak = effort_terms(sol.u, u_ref, ts, cost)
    total = tracking + cost.control_weight * effort + cost.limit_weight * penalty
    saturation = jnp.mean(sol.saturation_fraction)
    return MemberCost(total, tracking, effort, penalty, peak, saturation, sol.status)


def _member_costs(params, system, controller, members, cost, deployment, options, lanes):
    if not isinstance(params, AbstractGainParameters):
        raise ValueError(
            f"`params` must be a PositiveGains or NaturalFrequencyGains, got "
            f"{type(params).__name__}."
        )
    controller = eqx.tree_at(lambda c: c.gains, controller, params.to_gains())
    return jax.vmap(
        lambda x0, theta, key: member_cost(
            system, controller, x0, theta, key, cost, options, deployment, lanes
        )
    )(members.x0, members.theta, members.noise_keys)


@host_checked_jit
def _batch_cost(params, system, controller, members, cost, deployment, options):
    parts = _member_costs(params, system, controller, members, cost, deployment, options, True)
    return jnp.mean(parts.total), parts


def batch_cost(
    params: AbstractGainParameters,
    system,
    controller,
    members,
    cost: TuningCost,
    deployment=None,
    *,
    options: SolverOptions | None = None,
):
    """The tuning cost J (`TuningCost`) on a batch: the mean of the member costs.

    **Arguments:**

    - `params`: the gains, a `PositiveGains` or `NaturalFrequencyGains`.
    - `system`, `controller`: the closed loop (the controller's gains are replaced).
    - `members`: a `TuningMembers` (`sample_members`), or flat initial states
      (`sample_initial_states`) with the system's real parameters.
    - `cost`: a `TuningCost`.
    - `deployment`: a `Deployment` (the sampled-data loop on the cost's grid), or
      ``None`` for the continuous loop.
    - `options`: how the closed loop is solved, a `SolverOptions` (``None``:
      ``solver_options("tuning")``).

    **Returns:** ``(J, statuses)``.

    **Raises:** `ValueError` for `params` of another type, `members` that are not a
    non-empty batch of this closed loop, or `options` the tuning path does not take
    (`tuning_options`).
    """
    value, parts = batch_cost_parts(
        params, system, controller, members, cost, deployment, options=options
    )
    return value, parts.status


def batch_cost_parts(
    params, system, controller, members, cost, deployment=None, *, options=None
):
    """`batch_cost` with each member's `MemberCost`: ``(J, parts)``."""
    members, cost, options = checked_batch(system, controller, members, cost, options)
    return _batch_cost(params, system, controller, members, cost, deployment, options)


def checked_batch(system, controller, members, cost, options):
    """What the compiled programs take: the `members` as `TuningMembers`, the cost as a
    static, hashable argument (its sampler drew the members already, so it is dropped)
    and the checked `options` (`tuning_options`)."""
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    members = as_members(system, controller, members)
    return members, dataclasses.replace(cost, sampler=None), tuning_options(options)


def default_adjoint(system: MechanicalSystem, params: AbstractGainParameters):
    """How `tune` differentiates the solve when not told: forward mode
    (``diffrax.ForwardMode``, one tangent per tuned number) where the right-hand side runs
    vmapped (the recursive robot chains) and the tuned numbers are few (<= 64); reverse
    mode (``diffrax.RecursiveCheckpointAdjoint``, on batch-last lanes) otherwise: there
    the vmapped forward solve costs several lane solves."""
    count = flat_parameters(params)[0].shape[0]
    if system.fast_paths.mass_action is not None and count <= 64:
        return diffrax.ForwardMode()
    return diffrax.RecursiveCheckpointAdjoint()


# Its reverse pass ran 1.2x slower with the classic emitters (benchmarks/README.md).
@host_checked_jit(xla_defaults=True)
def _reverse(params, system, controller, members, cost, deployment, options):
    # The observations of the effort grid have no reverse rule on lanes: vmapped there.
    lanes = cost.torque_limits is None

    def loss(p):
        parts = _member_costs(p, system, controller, members, cost, deployment, options, lanes)
        return jnp.mean(parts.total), parts

    (value, parts), grads = eqx.filter_value_and_grad(loss, has_aux=True)(params)
    return value, parts, grads


@host_checked_jit
def _forward(params, system, controller, members, cost, deployment, options):
    flat, unravel = flat_parameters(params)
    if deployment is not None:  # the sampled loop takes fixed steps: jvp through it
        options = with_adjoint(options, diffrax.ForwardMode())

        def loss(f):
            parts = _member_costs(
                unravel(f), system, controller, members, cost, deployment, options, False
            )
            return jnp.mean(parts.total), parts

        def directional(tangent):
            return jax.jvp(loss, (flat,), (tangent,), has_aux=True)

        basis = jnp.eye(flat.shape[0], dtype=flat.dtype)
        value, slopes, parts = jax.vmap(directional, out_axes=(None, 0, None))(basis)
        return value, parts, unravel(slopes)
    from ._sensitivities import member_cost_with_tangents

    parts, slopes = jax.vmap(
        lambda x0, theta: member_cost_with_tangents(
            system, controller, x0, theta, flat, unravel, cost, options
        )
    )(members.x0, members.theta)
    return jnp.mean(parts.total), parts, unravel(jnp.mean(slopes, axis=0))


def batch_cost_and_grad(
    params: AbstractGainParameters,
    system,
    controller,
    members,
    cost: TuningCost,
    deployment=None,
    *,
    options: SolverOptions | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
):
    """`batch_cost` and its gradient through the solve (jit-compiled).

    **Arguments:** as `batch_cost`, and `adjoint`: ``diffrax.ForwardMode()`` (forward
    mode: one tangent per tuned number, so cheap when they are few; on the continuous
    loop, forward sensitivities under the step control of `options`), any other diffrax
    adjoint (reverse mode through the solve with it), or ``None`` (`default_adjoint`).
    `adjoint` is the one home of the gradient's mode: `options` carry the default one.

    **Returns:** ``(J, statuses, dJ/dparams)``, the gradient of the type of `params`.

    **Raises:** `ValueError` as `batch_cost`, or for an `adjoint` that is not a diffrax
    one.
    """
    members, cost, options = checked_batch(system, controller, members, cost, options)
    adjoint = default_adjoint(system, params) if adjoint is None else adjoint
    if not isinstance(adjoint, diffrax.AbstractAdjoint):
        raise ValueError(f"`adjoint` must be a diffrax adjoint, got {type(adjoint).__name__}.")
    args = (params, system, controller, members, cost, deployment)
    if isinstance(adjoint, diffrax.ForwardMode):
        value, parts, grads = _forward(*args, options)
    else:
        value, parts, grads = _reverse(*args, with_adjoint(options, adjoint))
    return value, parts.status, grads
