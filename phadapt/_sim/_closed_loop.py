"""The closed loop: plant (12)-(13) + control law, its state, observations and solution."""

import enum

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_concrete
from .._controllers import AbstractController
from .._custom_types import Array, Bool, Float, Int, Vector
from .._systems import MechanicalSystem, smallest_eigenvalue

#: A sampled loop has `Status.DIVERGED` once its q, p or estimates exceed this times
#: ``1 + max |x(0)|``: no tracking loop moves 1e12 times its initial scale, and the bound
#: lies far below overflow (1e308 in float64, 3e38 in float32), so a member growing
#: without bound is caught while its numbers are still finite (the integrals, squares of
#: those, are left out: they would cross first and say nothing more).
DIVERGENCE_BOUND = 1e12

#: Integrals accumulated inside the ODE: int ||qbar||^2, int ||ybar||^2, int ||u||^2.
NUM_INTEGRALS = 3


class Status(enum.IntEnum):
    """Outcome of one closed-loop solve (one batch member), an `enum.IntEnum`:
    ``SUCCESS = 0``, ``MAX_STEPS_REACHED = 1`` (raise ``max_steps`` in `solver_options`),
    ``SOLVER_FAILURE = 2`` (step size underflow or another diffrax failure) and
    ``NON_FINITE = 3`` (the solver finished but the state holds NaN or inf) and
    ``DIVERGED = 4`` (a sampled-data loop whose state left every sane bound: its fixed
    steps never fail on their own).
    """

    SUCCESS = 0
    MAX_STEPS_REACHED = 1
    SOLVER_FAILURE = 2  # step size underflow or another diffrax failure
    NON_FINITE = 3  # NaN or inf in the state, or in the right-hand side at the start
    DIVERGED = 4  # a sampled loop's state beyond `DIVERGENCE_BOUND` times its scale

    def advice(self) -> str:
        """What a failure of this kind means and what to change (for error messages)."""
        return _ADVICE[self]


_ADVICE = {
    Status.SUCCESS: "the solve succeeded",
    Status.MAX_STEPS_REACHED: "the solver used its whole step budget: raise `max_steps`, "
    "shorten the horizon or loosen the tolerances",
    Status.SOLVER_FAILURE: "the step size underflowed or diffrax failed otherwise: loosen "
    "the tolerances or check the model for stiffness",
    Status.NON_FINITE: "the state or its rate is NaN or inf (an overflow, or NaN from the "
    "model, the trajectory or the initial state): check those values; raising `max_steps` "
    "will not help",
    Status.DIVERGED: f"the sampled loop diverged (its state grew beyond "
    f"{DIVERGENCE_BOUND:g} times its initial scale): raise the sample rate, shorten the "
    "delay or lower the gains",
}


class StateLayout(eqx.Module):
    """Slices of the flat closed-loop state ``x = [q, p, zhat, integrals]``.

    One flat array keeps the solver's carry small (cheaper steps and gradients).
    """

    dof: int = eqx.field(static=True)
    num_adaptive: int = eqx.field(static=True)

    @property
    def size(self) -> int:
        return 2 * self.dof + self.num_adaptive + NUM_INTEGRALS

    def split(self, x):
        k, m = self.dof, self.num_adaptive
        return x[:k], x[k : 2 * k], x[2 * k : 2 * k + m], x[2 * k + m :]

    def join(self, q, p, zhat, integrals):
        return jnp.concatenate([q, p, zhat, integrals])


def _layout(system: MechanicalSystem, controller: AbstractController) -> StateLayout:
    return StateLayout(system.dof, controller.num_adaptive_states(system))


def check_closed_loop(system, controller) -> None:
    """Refuse a `system` or `controller` of the wrong type, or a controller built for a
    system of other sizes (its gains and trajectory fit ``controller.dof`` joints and
    ``controller.num_parameters`` uncertain parameters). Static: safe under a trace."""
    if not isinstance(system, MechanicalSystem):
        raise ValueError(f"`system` must be a MechanicalSystem, got {type(system).__name__}.")
    if not isinstance(controller, AbstractController):
        raise ValueError(
            f"`controller` must be an AbstractController, got {type(controller).__name__}."
        )
    built = (controller.dof, controller.num_parameters)
    if built != (system.dof, system.num_parameters):
        raise ValueError(
            f"The controller was built for a system with dof={built[0]} and {built[1]} "
            f"uncertain parameters; this `system` has dof={system.dof} and "
            f"{system.num_parameters} ({list(system.parameter_names)}): build the "
            "controller with this system."
        )


def _zhat_or_zeros(system, zhat):
    # The non-adaptive law carries no estimates; it sees zhat = 0.
    if zhat.shape[0] == system.num_parameters:
        return zhat
    return jnp.zeros(system.num_parameters, zhat.dtype)


def _rates(t, x, system: MechanicalSystem, controller: AbstractController):
    """The closed-loop vector field and the input: ``(x', u, q', zhat)``."""
    layout = _layout(system, controller)
    q, p, zhat, _ = layout.split(x)
    theta = system.real
    qdot = system.velocity(q, p, theta)
    u, zhat_dot = controller.control(system, t, q, qdot, _zhat_or_zeros(system, zhat))
    pdot = system.momentum_rate(q, qdot, u, theta)
    qd, qd1, _ = controller.trajectory.derivatives(t)
    qbar, ybar = q - qd, qdot - qd1
    integrands = jnp.stack([qbar @ qbar, ybar @ ybar, u @ u])
    xdot = layout.join(qdot, pdot, zhat_dot[: layout.num_adaptive], integrands)
    return xdot, u, qdot, zhat


def rates_and_input(t, x, system: MechanicalSystem, controller: AbstractController):
    """``(x', u)``: the closed loop's right-hand side (`vector_field`) and the input (33)
    at ``(t, x)``, from one evaluation."""
    xdot, u, _, _ = _rates(t, x, system, controller)
    return xdot, u


def vector_field(t, x, args):
    """The closed-loop right-hand side ``x' = f(t, x)``: the plant (12)-(13) driven by the
    controller, the adaptive state's rate (34) and the rates of the running integrals.

    **Arguments:**

    - `t`: the time.
    - `x`: the flat state ``[q, p, zhat, integrals]`` (`initial_state`).
    - `args`: ``(system, controller)``, as diffrax passes it.

    **Returns:** ``x'``, the shape of `x`.
    """
    system, controller = args
    return _rates(t, x, system, controller)[0]


def lyapunov(t, x, system: MechanicalSystem, controller: AbstractController):
    """The controller's Lyapunov function at state ``x`` (H of eq. (36) for the PH laws),
    with the plant's real parameters.

    **Arguments:**

    - `t`: the time.
    - `x`: the flat state (`initial_state`).
    - `system`, `controller`: the closed loop.

    **Returns:** a scalar.
    """
    q, p, zhat, _ = _layout(system, controller).split(x)
    return controller.lyapunov(system, t, q, p, _zhat_or_zeros(system, zhat))


def lyapunov_and_rate(t, x, xdot, system, controller):
    """`lyapunov` at ``(t, x)`` and its rate along ``xdot`` (the closed loop's field, or
    the sampled loop's held flow): `AbstractController.lyapunov_and_rate`."""
    layout = _layout(system, controller)
    q, p, zhat, _ = layout.split(x)
    qdot, pdot, zhat_dot, _ = layout.split(xdot)
    zhat, zhat_dot = _zhat_or_zeros(system, zhat), _zhat_or_zeros(system, zhat_dot)
    return controller.lyapunov_and_rate(system, t, q, p, zhat, (qdot, pdot, zhat_dot))


class Observation(eqx.Module):
    qbar: Vector
    ybar: Vector
    u: Vector
    estimates: Vector
    lyapunov: Float[Array, ""]
    lyapunov_rate: Float[Array, ""]
    dissipation: Float[Array, ""]
    lambda_min: Float[Array, ""]


#: Saved times observed together when a batch of members is observed on lanes
#: (`solve_on_lanes`, `solve_batch`): one vmap over all 401 of them would make every
#: intermediate of the observation an array over (times x members), out of cache.
OBSERVE_TIMES_PER_STEP = 32

#: (time, member) pairs observed together, where the members observed at once are known
#: (`observe_saved`'s `observed_members`): fewer times per group for a large vmap, whose
#: intermediates (a robot's 7 x 7 matrices per pair) would leave the cache otherwise
#: (benchmarks/NOTES.md, "The observation in groups of pairs").
OBSERVED_PAIRS = 128


def _times_per_group(observed_members: int) -> int:
    members = max(int(observed_members), 1)
    return max(1, min(OBSERVE_TIMES_PER_STEP, OBSERVED_PAIRS // members))


def observe(t, x, system: MechanicalSystem, controller: AbstractController) -> Observation:
    """Everything derived from one state: errors, input, H (36) and its rate.

    ``lyapunov_rate`` is ``dH/dt`` along the vector field, by one JVP of H in the
    direction ``(1, f(t, x))``; eq. (38) says it equals ``-dissipation`` (the
    controller's own certificate, `AbstractController.dissipation`).
    """
    return _observe_and_rate(t, x, system, controller)[0]


def observe_and_check(t, x, system, controller) -> tuple[Observation, Bool[Array, ""]]:
    """`observe`, and whether the vector field at ``(t, x)`` is finite (from the same
    evaluation: a solve checks its start with it, without another copy of the field)."""
    obs, xdot = _observe_and_rate(t, x, system, controller)
    return obs, jnp.all(jnp.isfinite(xdot))


def _observe_and_rate(t, x, system, controller):
    layout = _layout(system, controller)
    xdot, u, qdot, zhat = _rates(t, x, system, controller)
    q = layout.split(x)[0]
    qd, qd1, _ = controller.trajectory.derivatives(t)
    qbar, ybar = q - qd, qdot - qd1
    value, rate = lyapunov_and_rate(t, x, xdot, system, controller)
    total_damping = system.damping_matrix(q, qdot, system.real) + controller.gains.kd
    sym = 0.5 * (total_damping + total_damping.T)
    obs = Observation(
        qbar=qbar,
        ybar=ybar,
        u=u,
        estimates=controller.estimates(system, _zhat_or_zeros(system, zhat)),
        lyapunov=value,
        lyapunov_rate=rate,
        dissipation=controller.dissipation(system, t, q, qdot),
        lambda_min=smallest_eigenvalue(sym),
    )
    return obs, xdot


def observe_saved(observation, ts, ys, extra=None, *, observed_members: int = 1):
    """``observation(t, y)`` at every saved ``(ts[i], ys[i])``, in a loop over groups of
    `OBSERVE_TIMES_PER_STEP` times (leaves time first); fewer where a vmap around it
    observes `observed_members` members together: about ``OBSERVED_PAIRS /
    observed_members`` times per group, at least one.

    The times are padded to a whole number of groups: ``lax.map``'s remainder would be
    a second compiled copy of the observation (for a robot arm, seconds of compile).
    `extra` ``(t, y)``, if given, is observed in the first padded slot and returned
    apart: ``(observations, observation of extra)``.
    """
    count = ts.shape[0]
    needed = count + (extra is not None)
    group = min(_times_per_group(observed_members), needed)
    padded = -(-needed // group) * group
    pad_t, pad_y = (ts[0], ys[0]) if extra is None else extra
    pad_ts = jnp.broadcast_to(jnp.asarray(pad_t, ts.dtype), (padded - count,))
    pad_ys = jnp.broadcast_to(pad_y, (padded - count, *ys.shape[1:])).astype(ys.dtype)
    obs = jax.lax.map(
        lambda ty: observation(*ty),
        (jnp.concatenate([ts, pad_ts]), jnp.concatenate([ys, pad_ys])),
        batch_size=group,
    )
    saved = jax.tree.map(lambda leaf: leaf[:count], obs)
    if extra is None:
        return saved
    return saved, jax.tree.map(lambda leaf: leaf[count], obs)


class ClosedLoopSolution(eqx.Module):
    """One closed-loop simulation, sampled at ``ts`` (arrays have time first; under vmap,
    members first).

    **Fields:**

    - `ts`: the save times.
    - `q`, `p`, `zhat`: the state; `qbar = q - q_d`, `ybar = q' - q_d'`; `u` the input.
    - `estimates`: physical estimates ``nominal + zhat`` (columns: `parameter_names`).
    - `lyapunov`: the controller's Lyapunov function (H of eq. (36) for the PH laws);
      `dissipation`: its claimed decay rate (``ybar^T (D + Kd) ybar``, eq. (38)).
    - `energy_residual`: ``dH/dt + dissipation`` pointwise, zero by eq. (38)
      for the adaptive law (not for the nominal law, whose model is wrong).
    - `ise`, `ybar_l2_squared`, `control_effort`: running integrals of ``||qbar||^2``,
      ``||ybar||^2``, ``||u||^2``, accumulated inside the ODE (exact, not from samples).
    - `lambda_min`: smallest eigenvalue of ``D + Kd`` met at the saved times, eq. (45).
    - `status`: a `Status` code; `num_steps`: accepted solver steps (plant substeps of
      a sampled-data solve).
    - `saturation_fraction`: per joint, the fraction of samples whose commanded torque
      hit its limit (zeros without a `Deployment`'s torque limits).
    - `balance`: what the certificate is worth: ``"exact"`` (``energy_residual`` is zero
      and the bound (45) holds), ``"inequality"`` (projection: residual <= 0, (45) holds)
      or ``"none"`` (a wrong model, sigma-modification, dead zone, sampling, noise or a
      disturbance: `energy_residual` is the unaccounted power, (45) is no guarantee);
      `certificate_holds` is ``balance != "none"``.
    - `parameter_names`: the system's uncertain parameters, in order.

    The property `l2_bound` is ``H(0) / lambda_min``, the bound (45) on
    ``int ||ybar||^2`` (compare with ``ybar_l2_squared[-1]``); `succeeded` is
    ``status == Status.SUCCESS``.
    """

    ts: Float[Array, " t"]
    q: Float[Array, "t k"]
    p: Float[Array, "t k"]
    zhat: Float[Array, "t m"]
    qbar: Float[Array, "t k"]
    ybar: Float[Array, "t k"]
    u: Float[Array, "t k"]
    estimates: Float[Array, "t m"]
    lyapunov: Float[Array, " t"]
    dissipation: Float[Array, " t"]
    energy_residual: Float[Array, " t"]
    ise: Float[Array, " t"]
    ybar_l2_squared: Float[Array, " t"]
    control_effort: Float[Array, " t"]
    lambda_min: Float[Array, ""]
    status: Int[Array, ""]
    num_steps: Int[Array, ""]
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    saturation_fraction: Float[Array, " k"] | None = None
    balance: str = eqx.field(static=True, default="exact")

    @property
    def certificate_holds(self) -> bool:
        return self.balance != "none"

    @property
    def l2_bound(self):
        """``H(0) / lambda_min(D + Kd)``: the bound of eq. (45) on ``int ||ybar||^2``."""
        return self.lyapunov[..., 0] / self.lambda_min

    @property
    def succeeded(self):
        return self.status == Status.SUCCESS


def status_code(result, ys) -> Int[Array, ""]:
    """The `Status` of a diffrax `result` whose saved states are `ys`."""
    finite = jnp.all(jnp.isfinite(ys))
    return jnp.where(
        result == diffrax.RESULTS.successful,
        jnp.where(finite, Status.SUCCESS, Status.NON_FINITE),
        jnp.where(
            result == diffrax.RESULTS.max_steps_reached,
            Status.MAX_STEPS_REACHED,
            Status.SOLVER_FAILURE,
        ),
    ).astype(jnp.int32)


def solution_from_states(
    system: MechanicalSystem,
    controller: AbstractController,
    ts: Float[Array, " t"],
    xs: Float[Array, "t n"],
    result,
    num_steps,
    obs: Observation | None = None,
    saturation_fraction=None,
    balance: str | None = None,
) -> ClosedLoopSolution:
    """One member's `ClosedLoopSolution` from its saved states ``xs`` and the solver's
    `result` (shared by `solve` and the batch-last solver). `obs`: the `observe` of
    every saved state, time first, if the caller computed it already."""
    layout = _layout(system, controller)
    if obs is None:
        obs = jax.vmap(lambda t, x: observe(t, x, system, controller))(ts, xs)
    q, p, zhat, integrals = jax.vmap(layout.split)(xs)
    if layout.num_adaptive == 0:
        zhat = jnp.zeros((ts.shape[0], system.num_parameters), xs.dtype)
    return ClosedLoopSolution(
        ts=ts,
        q=q,
        p=p,
        zhat=zhat,
        qbar=obs.qbar,
        ybar=obs.ybar,
        u=obs.u,
        estimates=obs.estimates,
        lyapunov=obs.lyapunov,
        dissipation=obs.dissipation,
        energy_residual=obs.lyapunov_rate + obs.dissipation,
        ise=integrals[:, 0],
        ybar_l2_squared=integrals[:, 1],
        control_effort=integrals[:, 2],
        lambda_min=jnp.min(obs.lambda_min),
        status=status_code(result, xs),
        num_steps=jnp.asarray(num_steps),
        parameter_names=system.parameter_names,
        saturation_fraction=jnp.zeros(system.dof, xs.dtype)
        if saturation_fraction is None
        else saturation_fraction,
        balance=controller.balance if balance is None else balance,
    )


def initial_state(
    system: MechanicalSystem,
    controller: AbstractController,
    q0=None,
    p0=None,
    zhat0=None,
) -> Float[Array, " n"]:
    """The flat initial state ``[q0, p0, zhat0, 0, 0, 0]`` (the last three: the running
    integrals of ``||qbar||^2``, ``||ybar||^2``, ``||u||^2``) that `solve` takes.

    **Arguments:**

    - `system`, `controller`: the closed loop (they fix the sizes).
    - `q0`, `p0`: position and momentum, shape ``(k,)``; zeros by default.
    - `zhat0`: the initial estimate error, shape ``(m,)`` for an adaptive law; zeros by
      default.

    **Returns:** the state vector, float64 (with x64 on).

    **Raises:** `ValueError` for a part that is not numbers, of the wrong shape or with
    NaN or inf, or for a controller built for a system of other sizes.
    """
    check_closed_loop(system, controller)
    layout = _layout(system, controller)
    dtype = system.nominal.dtype
    parts = []
    for name, value, size in (
        ("q0", q0, system.dof),
        ("p0", p0, system.dof),
        ("zhat0", zhat0, layout.num_adaptive),
    ):
        if value is None:
            value = jnp.zeros(size, dtype)
        else:
            message = f"`{name}` must be an array of {size} numbers, got {value!r}."
            value = as_numbers(value, dtype, message=message, xp=jnp)
        if value.shape != (size,):
            raise ValueError(f"`{name}` must have shape ({size},), got {value.shape}.")
        if is_concrete(value) and not bool(jnp.all(jnp.isfinite(value))):
            raise ValueError(f"`{name}` contains NaN or inf: {np.asarray(value)}.")
        parts.append(value)
    return jnp.concatenate([*parts, jnp.zeros(NUM_INTEGRALS, dtype)])
