"""The tuning cost J: who the members are, what each one costs, and its gradient
through the solve (forward or reverse mode)."""

import dataclasses
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._batch import member_inputs
from .._checks import is_integer
from .._compile import host_checked_jit
from .._controllers import AbstractController
from .._custom_types import Array, Float
from .._sim import (
    JOB_DEFAULTS,
    Actuator,
    Deployment,
    SolverOptions,
    StateLayout,
    check_closed_loop,
    initial_state,
    solve,
    solve_deployed,
    solve_on_lanes,
    solver_options,
)
from .._systems import MechanicalSystem, inverse_dynamics
from ._parameters import AbstractGainParameters, flat_parameters

_TUNING = JOB_DEFAULTS["tuning"]


@dataclasses.dataclass(frozen=True)
class TuningCost:
    """The tuning cost, written into every result. Per member ``i``::

        J_i = (1/T) int_0^T ||qbar||^2 dt + w_u E_i + w_lim P_i,     J = mean_i J_i

    - without `torque_limits`: ``E_i = (1/T) int ||u||^2 dt`` (a state of the ODE, exact
      to the solver tolerance) and ``P_i = 0``;
    - with `torque_limits` ``tau``: the effort the gains add, relative to the limits,
      ``E_i = (1/T) int sum_j ((u_j - u_ref_j) / tau_j)^2 dt`` with ``u_ref`` the torque
      the desired motion needs under the member's real model (`inverse_dynamics`: gravity
      and the motion's own inertia, which no gain changes, do not count), and the
      penalty ``P_i = (1/T) int sum_j max(0, |u_j| / tau_j - 1)^2 dt`` on the commanded
      torque beyond the limits; both by the trapezoid rule on a grid of `save_rate`
      points per second.

    Members: ``qbar(0)`` uniform in ``[-q0_spread, q0_spread]^k`` around ``q_d(0)``,
    ``p(0) = p0``, ``zhat(0) = 0`` and the system's real parameters; or, with a
    `sampler` (as `phadapt.monte_carlo` takes one: `UniformSampler`, a robot case's
    payload sampler), each member's initial state and real parameters from its draw, so
    the gains are tuned for the distribution of plants the user expects.

    **Arguments:**

    - `horizon`: ``T`` [s] (20).
    - `control_weight`: ``w_u`` (1e-4).
    - `q0_spread`: [rad] (0.5); `p0`: the initial momentum (0). Unused with a `sampler`.
    - `sampler`: a `phadapt.Sampler`, or ``None`` (the default above).
    - `torque_limits`: per joint [N m], or ``None``.
    - `limit_weight`: ``w_lim`` (100: a torque 10 % over its limit costs as much as a
      tracking error of 0.1 rad).
    - `save_rate`: grid points per second for ``E`` and ``P`` with limits (50).
    - `rtol`, `atol`, `max_steps`: the solve (defaults of ``JOB_DEFAULTS["tuning"]``).

    **Raises:** `ValueError` for a `horizon`, `rtol`, `atol` or `save_rate` that is not a
    positive finite number, a weight or `q0_spread` that is negative or not finite, a
    `p0` that is not finite, `torque_limits` that are not positive finite numbers, a
    `sampler` that is not callable, or a `max_steps` that is not a positive integer.
    """

    horizon: float = 20.0
    control_weight: float = 1e-4
    q0_spread: float = 0.5
    p0: float = 0.0
    rtol: float = _TUNING.rtol
    atol: float = _TUNING.atol
    max_steps: int = _TUNING.max_steps
    sampler: object = None
    torque_limits: tuple[float, ...] | None = None
    limit_weight: float = 100.0
    save_rate: float = 50.0

    def __post_init__(self):
        for name, least, strict in (
            ("horizon", 0.0, True),
            ("rtol", 0.0, True),
            ("atol", 0.0, True),
            ("save_rate", 0.0, True),
            ("control_weight", 0.0, False),
            ("limit_weight", 0.0, False),
            ("q0_spread", 0.0, False),
            ("p0", -math.inf, False),
        ):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"`{name}` must be a number, got {value!r}.") from None
            above = number > least if strict else number >= least
            if not (math.isfinite(number) and above):
                bound = (
                    "positive and finite"
                    if strict
                    else "finite" + (" and >= 0" if least == 0 else "")
                )
                raise ValueError(f"`{name}` must be {bound}, got {value!r}.")
        steps = self.max_steps
        if not is_integer(steps) or steps < 1:
            raise ValueError(f"`max_steps` must be a positive integer, got {steps!r}.")
        if self.sampler is not None and not callable(self.sampler):
            raise ValueError(
                "`sampler` must be a phadapt.Sampler (sampler(key, index, system, "
                f"controller) -> Sample), got {type(self.sampler).__name__}."
            )
        if self.torque_limits is not None:
            try:
                limits = np.asarray(self.torque_limits, float).reshape(-1)
            except (TypeError, ValueError):
                limits = np.array([np.nan])
            if limits.size == 0 or not np.all(np.isfinite(limits) & (limits > 0)):
                raise ValueError(
                    f"`torque_limits` must be positive finite numbers, got {self.torque_limits!r}."
                )
            object.__setattr__(self, "torque_limits", tuple(float(v) for v in limits))

    def options(self, adjoint: diffrax.AbstractAdjoint | None = None) -> SolverOptions:
        """The cost's `SolverOptions`: the tuning defaults with this cost's tolerances."""
        return solver_options(
            "tuning", rtol=self.rtol, atol=self.atol, max_steps=self.max_steps, adjoint=adjoint
        )

    def identity(self) -> dict:
        """Every field as JSON-safe values (a checkpoint compares them on resume)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["sampler"] = None if self.sampler is None else repr(self.sampler)
        out["torque_limits"] = None if self.torque_limits is None else list(self.torque_limits)
        return out

    def describe(self, train_batch: int, heldout_batch: int) -> dict:
        limited = self.torque_limits is not None
        effort = (
            "E = (1/T) int sum_j ((u_j - u_ref_j) / tau_j)^2 dt, "
            "P = (1/T) int sum_j max(0, |u_j| / tau_j - 1)^2 dt (trapezoid, "
            f"{self.save_rate:g} points/s)"
            if limited
            else "E = (1/T) int ||u||^2 dt, P = 0"
        )
        members = (
            {
                "qbar0": f"uniform in [-{self.q0_spread}, {self.q0_spread}]^k rad",
                "p0": f"{self.p0} (all joints)",
                "zhat0": "0",
                "parameters": "the system's real parameters",
            }
            if self.sampler is None
            else {"sampler": repr(self.sampler), "zhat0": "0"}
        )
        return {
            "formula": "J = mean_i [(1/T) int_0^T ||qbar||^2 dt + w_u E_i + w_lim P_i]",
            "effort": effort,
            "T": self.horizon,
            "w_u": self.control_weight,
            "w_lim": self.limit_weight if limited else 0.0,
            "torque_limits": None if not limited else list(self.torque_limits),
            "train_batch": train_batch,
            "heldout_batch": heldout_batch,
            "distributions": members,
            "solver": f"Tsit5, PID rtol={self.rtol}, atol={self.atol}, dt0={_TUNING.dt0}",
        }

    def save_times(self, deployment: Deployment | None = None):
        """The grid of the effort terms: ``[0, T]`` without torque limits, else
        `save_rate` points per second (a whole number of samples apart when sampled)."""
        if self.torque_limits is None:
            return jnp.array([0.0, self.horizon])
        intervals = max(1, round(self.horizon * self.save_rate))
        if deployment is not None and deployment.sample_rate is not None:
            samples = round(self.horizon * deployment.sample_rate)
            intervals = min(intervals, samples)
            while samples % intervals:
                intervals -= 1
        return jnp.linspace(0.0, self.horizon, intervals + 1)


class TuningMembers(eqx.Module):
    """The members of a tuning batch: flat initial states and each one's real
    parameters (`sample_members`).

    **Fields:** `x0` ``(n, state)``, `theta` ``(n, m)``.
    """

    x0: Float[Array, "n state"]
    theta: Float[Array, "n m"]

    @property
    def size(self) -> int:
        return int(self.x0.shape[0])


def sample_members(
    system: MechanicalSystem,
    controller: AbstractController,
    cost: TuningCost,
    n: int,
    key: jax.Array,
) -> TuningMembers:
    """`n` members drawn from the cost's distribution (`TuningCost`): member ``i`` from
    ``fold_in(key, i)`` with a `sampler`, as `phadapt.monte_carlo` draws them.

    **Arguments:**

    - `system`, `controller`: the closed loop.
    - `cost`: a `TuningCost` (its `sampler`, or its `q0_spread` and `p0`).
    - `n`: the number of members; `key`: a ``jax.random.key``.

    **Returns:** a `TuningMembers`.

    **Raises:** `ValueError` for a `cost` that is not a `TuningCost`, an `n` that is not
    an integer >= 0, a controller built for a system of other sizes, or a sampler whose
    draws do not fit the system.
    """
    check_closed_loop(system, controller)
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    if not is_integer(n) or n < 0:
        raise ValueError(f"`n` must be an integer >= 0, got {n!r}.")
    if cost.sampler is None:
        qbar0 = jax.random.uniform(
            key, (n, system.dof), minval=-cost.q0_spread, maxval=cost.q0_spread, dtype=float
        )
        qd0 = controller.trajectory(0.0)
        p0 = jnp.full(system.dof, cost.p0)
        x0 = jax.vmap(lambda e: initial_state(system, controller, qd0 + e, p0))(qbar0)
        return TuningMembers(x0, jnp.broadcast_to(system.real, (n, system.num_parameters)))

    def one(i):
        _, safe, _ = member_inputs(cost.sampler, key, i, system, controller)
        x0 = initial_state(system.with_real(safe.theta), controller, safe.q0, safe.p0)
        return x0, safe.theta

    x0, theta = jax.vmap(one)(jnp.arange(n))
    return TuningMembers(x0, theta)


def sample_initial_states(system, controller, cost, n, key) -> Float[Array, "n state"]:
    """The flat initial states of `sample_members`.

    **Arguments:** as `sample_members`.

    **Returns:** an array ``(n, state)``, one flat state (`initial_state`) per row.

    **Raises:** `ValueError` as `sample_members`.
    """
    return sample_members(system, controller, cost, n, key).x0


def as_members(system, controller, members) -> TuningMembers:
    """`members` (a `TuningMembers`, or flat initial states with the system's real
    parameters), checked against this closed loop (shapes only: safe under a trace)."""
    check_closed_loop(system, controller)
    if not isinstance(members, TuningMembers):
        x0 = members
        check_states(system, controller, x0)
        members = TuningMembers(
            jnp.asarray(x0),
            jnp.broadcast_to(system.real, (np.shape(x0)[0], system.num_parameters)),
        )
    check_states(system, controller, members.x0)
    if np.shape(members.theta) != (members.x0.shape[0], system.num_parameters):
        raise ValueError(
            f"`theta` must be ({members.x0.shape[0]}, {system.num_parameters}), got "
            f"{np.shape(members.theta)}."
        )
    return members


def initial_state_size(system, controller) -> int:
    """The length of the flat state of `initial_state` for this closed loop."""
    return StateLayout(system.dof, controller.num_adaptive_states(system)).size


def check_states(system, controller, x0s) -> None:
    """Refuse `x0s` that are not a non-empty batch of flat initial states of this closed
    loop (shapes only: safe under a trace)."""
    check_closed_loop(system, controller)
    size = initial_state_size(system, controller)
    shape = np.shape(x0s)
    if len(shape) != 2 or shape[0] < 1 or shape[1] != size:
        raise ValueError(
            f"`x0s` must be a batch of flat initial states, shape (n, {size}) with n >= 1 "
            f"(`sample_initial_states`), got {shape}."
        )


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
    plant = system.with_real(theta)
    ts = cost.save_times(deployment)
    if deployment is None:
        sol = (solve_on_lanes if lanes else solve)(plant, controller, x0, ts, options=options)
    else:
        sol = solve_deployed(
            plant,
            controller,
            x0,
            ts,
            options=options,
            deployment=deployment,
            key=key,
            lanes=False,  # lane_batched's reverse mode takes one output array only
        )
    tracking = sol.ise[-1] / cost.horizon
    if cost.torque_limits is None:
        effort = sol.control_effort[-1] / cost.horizon
        penalty = jnp.zeros_like(effort)
        peak = jnp.full_like(effort, jnp.nan)
    else:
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
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(
        jnp.arange(members.size)
    )
    return jax.vmap(
        lambda x0, theta, key: member_cost(
            system, controller, x0, theta, key, cost, options, deployment, lanes
        )
    )(members.x0, members.theta, keys)


@host_checked_jit
def _batch_cost(params, system, controller, members, cost, deployment):
    parts = _member_costs(
        params, system, controller, members, cost, deployment, cost.options(), True
    )
    return jnp.mean(parts.total), parts


def batch_cost(
    params: AbstractGainParameters,
    system,
    controller,
    members,
    cost: TuningCost,
    deployment=None,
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

    **Returns:** ``(J, statuses)``.

    **Raises:** `ValueError` for `params` of another type, or `members` that are not a
    non-empty batch of this closed loop.
    """
    value, parts = batch_cost_parts(params, system, controller, members, cost, deployment)
    return value, parts.status


def batch_cost_parts(params, system, controller, members, cost, deployment=None):
    """`batch_cost` with each member's `MemberCost`: ``(J, parts)``."""
    members = as_members(system, controller, members)
    return _batch_cost(params, system, controller, members, traced_cost(cost), deployment)


def traced_cost(cost: TuningCost) -> TuningCost:
    """The cost as the compiled programs take it (a static, hashable argument): the
    sampler is used only to draw the members, before."""
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    return dataclasses.replace(cost, sampler=None)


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
def _reverse(params, system, controller, members, cost, deployment, adjoint):
    # The observations of the effort grid have no reverse rule on lanes: vmapped there.
    lanes = cost.torque_limits is None

    def loss(p):
        parts = _member_costs(
            p, system, controller, members, cost, deployment, cost.options(adjoint), lanes
        )
        return jnp.mean(parts.total), parts

    (value, parts), grads = eqx.filter_value_and_grad(loss, has_aux=True)(params)
    return value, parts, grads


@host_checked_jit
def _forward(params, system, controller, members, cost, deployment):
    flat, unravel = flat_parameters(params)
    if deployment is not None:  # the sampled loop takes fixed steps: jvp through it
        options = cost.options(diffrax.ForwardMode())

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
            system, controller, x0, theta, flat, unravel, cost, cost.options()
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
    adjoint: diffrax.AbstractAdjoint | None = None,
):
    """`batch_cost` and its gradient through the solve (jit-compiled).

    **Arguments:** as `batch_cost`, and `adjoint`: ``diffrax.ForwardMode()`` (forward
    mode: one tangent per tuned number, so cheap when they are few), any other diffrax
    adjoint (reverse mode through the solve with it), or ``None`` (`default_adjoint`).

    **Returns:** ``(J, statuses, dJ/dparams)``, the gradient of the type of `params`.

    **Raises:** `ValueError` as `batch_cost`, or for an `adjoint` that is not a diffrax
    one.
    """
    members, cost = as_members(system, controller, members), traced_cost(cost)
    adjoint = default_adjoint(system, params) if adjoint is None else adjoint
    if not isinstance(adjoint, diffrax.AbstractAdjoint):
        raise ValueError(f"`adjoint` must be a diffrax adjoint, got {type(adjoint).__name__}.")
    if isinstance(adjoint, diffrax.ForwardMode):
        value, parts, grads = _forward(params, system, controller, members, cost, deployment)
    else:
        value, parts, grads = _reverse(
            params, system, controller, members, cost, deployment, adjoint
        )
    return value, parts.status, grads
