"""Gradient-based tuning of Kp, Kd, Ka through the diffrax solve (optax)."""

import dataclasses
import json
import pathlib
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._controllers import AbstractController, Gains
from .._custom_types import Array, Float
from .._sim import (
    JOB_DEFAULTS,
    SolverOptions,
    check_deployment,
    initial_state,
    solve_deployed,
    solve_on_lanes,
    solver_options,
)
from .._systems import MechanicalSystem

_TUNING = JOB_DEFAULTS["tuning"]


class PositiveGains(eqx.Module):
    """Unconstrained parameters of positive definite gains.

    ``parameterization="log"``: diagonal gains ``K = diag(exp(raw))``.
    ``parameterization="cholesky"``: full gains ``K = L L^T`` with ``L`` lower triangular
    and ``diag(L) = exp(diag(raw))``, so every value of ``raw`` is a valid gain.
    """

    kp_raw: Array
    kd_raw: Array
    ka_raw: Array
    parameterization: str = eqx.field(static=True)

    @classmethod
    def from_gains(cls, gains: Gains, parameterization: str = "log") -> "PositiveGains":
        if parameterization == "log":
            raws = (jnp.log(jnp.diag(g)) for g in (gains.kp, gains.kd, gains.ka))
        elif parameterization == "cholesky":
            raws = (_cholesky_raw(g) for g in (gains.kp, gains.kd, gains.ka))
        else:
            raise ValueError(
                f"`parameterization` must be 'log' or 'cholesky', got {parameterization!r}."
            )
        return cls(*raws, parameterization=parameterization)

    def to_gains(self) -> Gains:
        to = _from_log_diagonal if self.parameterization == "log" else _from_cholesky_raw
        return Gains(to(self.kp_raw), to(self.kd_raw), to(self.ka_raw))


def _from_log_diagonal(raw):
    return jnp.diag(jnp.exp(raw))


def _from_cholesky_raw(raw):
    lower = jnp.tril(raw, -1) + jnp.diag(jnp.exp(jnp.diag(raw)))
    return lower @ lower.T


def _cholesky_raw(gain):
    lower = jnp.linalg.cholesky(gain)
    return jnp.tril(lower, -1) + jnp.diag(jnp.log(jnp.diag(lower)))


@dataclasses.dataclass(frozen=True)
class TuningCost:
    """The tuning cost, written into every result::

        J = mean over the batch of (1/T) int_0^T (||qbar||^2 + w_u ||u||^2) dt

    with ``qbar(0)`` uniform in ``[-q0_spread, q0_spread]^k`` around ``q_d(0)``,
    ``p(0) = p0`` (zero by default), ``zhat(0) = 0`` and the system's real parameters.
    The integrals are states of the ODE (exact to the solver tolerance).
    """

    horizon: float = 20.0
    control_weight: float = 1e-4
    q0_spread: float = 0.5
    p0: float = 0.0
    rtol: float = _TUNING.rtol
    atol: float = _TUNING.atol
    max_steps: int = _TUNING.max_steps

    def options(self) -> SolverOptions:
        """The cost's `SolverOptions`: the tuning defaults with this cost's tolerances."""
        return solver_options(
            "tuning", rtol=self.rtol, atol=self.atol, max_steps=self.max_steps
        )

    def describe(self, train_batch: int, heldout_batch: int) -> dict:
        return {
            "formula": "J = mean_batch (1/T) int_0^T (||qbar||^2 + w_u ||u||^2) dt",
            "T": self.horizon,
            "w_u": self.control_weight,
            "train_batch": train_batch,
            "heldout_batch": heldout_batch,
            "distributions": {
                "qbar0": f"uniform in [-{self.q0_spread}, {self.q0_spread}]^k rad",
                "p0": f"{self.p0} (all joints)",
                "zhat0": "0",
                "parameters": "the system's real parameters",
            },
            "solver": f"Tsit5, PID rtol={self.rtol}, atol={self.atol}, dt0={_TUNING.dt0}",
        }


def sample_initial_states(
    system: MechanicalSystem,
    controller: AbstractController,
    cost: TuningCost,
    n: int,
    key: jax.Array,
) -> Float[Array, "n state"]:
    """``n`` initial states of the cost's distribution (one row each)."""
    qbar0 = jax.random.uniform(
        key, (n, system.dof), minval=-cost.q0_spread, maxval=cost.q0_spread, dtype=float
    )
    qd0 = controller.trajectory(0.0)
    p0 = jnp.full(system.dof, cost.p0)
    return jax.vmap(lambda e: initial_state(system, controller, qd0 + e, p0))(qbar0)


def solve_for_cost(system, controller, x0, ts, cost: TuningCost):
    """One closed-loop solve with the cost's `SolverOptions` (on lanes when vmapped).

    Discretize-then-optimize with checkpointing (``RecursiveCheckpointAdjoint``): exact
    gradients of the discrete solve, memory O(log steps) per member. ``BacksolveAdjoint``
    would save memory but re-solves the adjoint backwards with its own error.
    """
    return solve_on_lanes(system, controller, x0, ts, options=cost.options())


def _member_costs(params, system, controller, x0s, cost: TuningCost, deployment=None):
    controller = eqx.tree_at(lambda c: c.gains, controller, params.to_gains())
    ts = jnp.array([0.0, cost.horizon])

    def one(x0, index):
        if deployment is None:
            sol = solve_for_cost(system, controller, x0, ts, cost)
        else:  # member i's sensor noise from fold_in(key(0), i): the same at every step
            key = jax.random.fold_in(jax.random.key(0), index)
            sol = solve_deployed(
                system,
                controller,
                x0,
                ts,
                options=cost.options(),
                deployment=deployment,
                key=key,
                lanes=False,  # lane_batched's reverse mode takes one output array only
            )
        integral = sol.ise[-1] + cost.control_weight * sol.control_effort[-1]
        return integral / cost.horizon, sol.status

    return jax.vmap(one)(x0s, jnp.arange(x0s.shape[0]))


@eqx.filter_jit
def batch_cost(
    params: PositiveGains, system, controller, x0s, cost: TuningCost, deployment=None
):
    """``(J, statuses)`` for the batch ``x0s`` (the mean of the member costs); under a
    `Deployment` (on the grid ``[0, horizon]``) if given."""
    costs, status = _member_costs(params, system, controller, x0s, cost, deployment)
    return jnp.mean(costs), status


@eqx.filter_jit
def batch_cost_and_grad(
    params: PositiveGains, system, controller, x0s, cost: TuningCost, deployment=None
):
    """``(J, statuses, dJ/dparams)``: `batch_cost` and its reverse-mode gradient."""

    def loss(p):
        costs, status = _member_costs(p, system, controller, x0s, cost, deployment)
        return jnp.mean(costs), status

    (value, status), grads = eqx.filter_value_and_grad(loss, has_aux=True)(params)
    return value, status, grads


@eqx.filter_jit
def _adam_step(params, opt_state, grads, optimizer):
    # optax mixes int32 step counts with floats; allow that under strict promotion.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state


@dataclasses.dataclass
class TuningResult:
    """What `tune` returns and writes to ``tuning.json``."""

    cost: dict
    initial_gains: dict
    final_gains: dict
    loss_history: list
    heldout: dict
    wall_time_s: float
    steps: int
    seed: int
    params: PositiveGains = dataclasses.field(repr=False)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("params")
        return d


def _checkpoint_paths(directory):
    directory = pathlib.Path(directory)
    return directory / "checkpoint.eqx", directory / "checkpoint.json"


def _save_checkpoint(directory, params, opt_state, history, step, meta):
    leaves_path, meta_path = _checkpoint_paths(directory)
    tmp = leaves_path.with_suffix(".tmp")
    eqx.tree_serialise_leaves(tmp, (params, opt_state))
    tmp.replace(leaves_path)  # atomic: a crash never leaves a half-written checkpoint
    meta_path.write_text(json.dumps({**meta, "step": step, "loss_history": history}))


def _load_checkpoint(directory, params, opt_state, meta):
    leaves_path, meta_path = _checkpoint_paths(directory)
    if not (leaves_path.exists() and meta_path.exists()):
        raise ValueError(f"No checkpoint to resume in {directory} (expected {leaves_path}).")
    saved = json.loads(meta_path.read_text())
    for key, value in meta.items():
        if saved.get(key) != value:
            raise ValueError(
                f"Cannot resume from {directory}: it was run with {key}={saved.get(key)!r}, "
                f"this run asks for {value!r}."
            )
    params, opt_state = eqx.tree_deserialise_leaves(leaves_path, (params, opt_state))
    return params, opt_state, saved["loss_history"], saved["step"]


def tune(
    system: MechanicalSystem,
    controller: AbstractController,
    *,
    steps: int = 200,
    train_batch: int = 64,
    heldout_batch: int = 256,
    seed: int = 0,
    cost: TuningCost | None = None,
    learning_rate: float = 0.05,
    parameterization: str = "log",
    optimizer: optax.GradientTransformation | None = None,
    checkpoint_dir=None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    deployment=None,
) -> TuningResult:
    """Tune the gains of `controller` by gradient descent on `cost` (Adam by default).

    The training batch and the held-out batch are drawn from `seed` (disjoint keys).
    With `checkpoint_dir`, the parameters, optimizer state and loss history are saved
    every `checkpoint_every` steps; ``resume=True`` continues from there and ends with
    exactly the result of an uninterrupted run. `deployment`: tune the gains of the
    sampled-data loop (a `Deployment`; the horizon a whole number of samples;
    gradients through the scan, zero through encoder rounding).
    """
    if steps < 0 or train_batch < 1 or heldout_batch < 1:
        raise ValueError("`steps` must be >= 0 and the batch sizes >= 1.")
    cost = TuningCost() if cost is None else cost
    deployment = check_deployment(deployment, [0.0, cost.horizon])
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    key_train, key_heldout = jax.random.split(jax.random.PRNGKey(seed))
    x_train = sample_initial_states(system, controller, cost, train_batch, key_train)
    x_heldout = sample_initial_states(system, controller, cost, heldout_batch, key_heldout)
    params0 = PositiveGains.from_gains(controller.gains, parameterization)
    params, opt_state = params0, optimizer.init(eqx.filter(params0, eqx.is_array))
    meta = {
        "seed": seed,
        "train_batch": train_batch,
        "learning_rate": learning_rate,
        "parameterization": parameterization,
        "cost": dataclasses.asdict(cost),
    }
    history, start_step = [], 0
    if resume:
        if checkpoint_dir is None:
            raise ValueError("`resume=True` needs `checkpoint_dir`.")
        params, opt_state, history, start_step = _load_checkpoint(
            checkpoint_dir, params, opt_state, meta
        )
    if checkpoint_dir is not None:
        pathlib.Path(checkpoint_dir).mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    bar = _progress(range(start_step, steps), progress, initial=start_step, total=steps)
    for step in bar:
        value, status, grads = batch_cost_and_grad(
            params, system, controller, x_train, cost, deployment
        )
        value = float(value)
        if not np.isfinite(value) or np.any(np.asarray(status) != 0):
            raise RuntimeError(
                f"Step {step}: the training cost is {value} with "
                f"{int(np.sum(np.asarray(status) != 0))} failed solves at gains "
                f"{params.to_gains().diagonals()}; lower the learning rate."
            )
        history.append(value)
        params, opt_state = _adam_step(params, opt_state, grads, optimizer)
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(J=f"{value:.4g}")
        if callback is not None:
            callback(step, value)
        done = step + 1
        if checkpoint_dir is not None and (done % checkpoint_every == 0 or done == steps):
            _save_checkpoint(checkpoint_dir, params, opt_state, history, done, meta)

    heldout_initial, _ = batch_cost(params0, system, controller, x_heldout, cost, deployment)
    heldout_final, _ = batch_cost(params, system, controller, x_heldout, cost, deployment)
    return TuningResult(
        cost=cost.describe(train_batch, heldout_batch),
        initial_gains=controller.gains.diagonals(),
        final_gains=params.to_gains().diagonals(),
        loss_history=history,
        heldout={"initial": float(heldout_initial), "final": float(heldout_final)},
        wall_time_s=time.perf_counter() - start,
        steps=steps,
        seed=seed,
        params=params,
    )


def _progress(iterable, enabled, **kwargs):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc="tuning", unit="step", **kwargs)
