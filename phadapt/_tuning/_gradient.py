"""Gradient-based tuning of Kp, Kd, Ka through the diffrax solve (optax)."""

import dataclasses
import hashlib
import io
import json
import math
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
from .._io import json_safe, write_atomic
from .._misc import host_checked_jit, is_integer, jit
from .._sim import (
    JOB_DEFAULTS,
    SolverOptions,
    StateLayout,
    Status,
    check_closed_loop,
    check_deployment,
    initial_state,
    solve_deployed,
    solve_on_lanes,
    solver_options,
)
from .._systems import MechanicalSystem

_TUNING = JOB_DEFAULTS["tuning"]


class PositiveGains(eqx.Module):
    """Unconstrained parameters of positive definite gains (what `tune` optimizes).

    ``parameterization="log"``: diagonal gains ``K = diag(exp(raw))``.
    ``parameterization="cholesky"``: full gains ``K = L L^T`` with ``L`` lower triangular
    and ``diag(L) = exp(diag(raw))``, so every value of ``raw`` is a valid gain.
    ``PositiveGains.from_gains(gains, parameterization)`` and ``to_gains()`` convert.

    **Arguments:**

    - `kp_raw`, `kd_raw`, `ka_raw`: the raw parameters.
    - `parameterization`: ``"log"`` or ``"cholesky"``.

    **Raises:** `ValueError` for another `parameterization`.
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

    **Arguments:**

    - `horizon`: ``T`` [s] (20).
    - `control_weight`: ``w_u`` (1e-4).
    - `q0_spread`: [rad] (0.5); `p0`: the initial momentum (0).
    - `rtol`, `atol`, `max_steps`: the solve (defaults of ``JOB_DEFAULTS["tuning"]``).

    **Raises:** `ValueError` for a `horizon`, `rtol` or `atol` that is not a positive
    finite number, a `control_weight` or `q0_spread` that is negative or not finite, a
    `p0` that is not finite, or a `max_steps` that is not a positive integer.
    """

    horizon: float = 20.0
    control_weight: float = 1e-4
    q0_spread: float = 0.5
    p0: float = 0.0
    rtol: float = _TUNING.rtol
    atol: float = _TUNING.atol
    max_steps: int = _TUNING.max_steps

    def __post_init__(self):
        for name, least, strict in (
            ("horizon", 0.0, True),
            ("rtol", 0.0, True),
            ("atol", 0.0, True),
            ("control_weight", 0.0, False),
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
    """Initial states drawn from the cost's distribution.

    **Arguments:**

    - `system`, `controller`: the closed loop.
    - `cost`: a `TuningCost` (its `q0_spread` and `p0`).
    - `n`: the number of states; `key`: a ``jax.random.key``.

    **Returns:** an array ``(n, state)``, one flat state (`initial_state`) per row.

    **Raises:** `ValueError` for a `cost` that is not a `TuningCost`, an `n` that is not an
    integer >= 0, or a controller built for a system of other sizes.
    """
    check_closed_loop(system, controller)
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    if not is_integer(n) or n < 0:
        raise ValueError(f"`n` must be an integer >= 0, got {n!r}.")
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


def _member_costs(params, system, controller, x0s, cost: TuningCost, deployment=None):
    check_states(system, controller, x0s)
    if not isinstance(params, PositiveGains):
        raise ValueError(f"`params` must be a PositiveGains, got {type(params).__name__}.")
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


@host_checked_jit
def batch_cost(
    params: PositiveGains, system, controller, x0s, cost: TuningCost, deployment=None
):
    """The tuning cost J (`TuningCost`) on a batch (the mean of the member costs).

    **Arguments:**

    - `params`: the gains, a `PositiveGains`.
    - `system`, `controller`: the closed loop (the controller's gains are replaced).
    - `x0s`: the batch of flat initial states (`sample_initial_states`).
    - `cost`: a `TuningCost`.
    - `deployment`: a `Deployment` (sampled-data loop on the grid ``[0, horizon]``), or
      ``None`` for the continuous loop.

    **Returns:** ``(J, statuses)``.

    **Raises:** `ValueError` for `params` that are not a `PositiveGains`, or `x0s` that
    are not a non-empty batch of initial states of this closed loop.
    """
    costs, status = _member_costs(params, system, controller, x0s, cost, deployment)
    return jnp.mean(costs), status


# Its reverse pass ran 1.2x slower with the classic emitters (benchmarks/README.md).
@host_checked_jit(xla_defaults=True)
def batch_cost_and_grad(
    params: PositiveGains, system, controller, x0s, cost: TuningCost, deployment=None
):
    """`batch_cost` and its reverse-mode gradient through the solve (jit-compiled).

    **Arguments:** as `batch_cost`.

    **Returns:** ``(J, statuses, dJ/dparams)``, the gradient a `PositiveGains`.

    **Raises:** `ValueError` as `batch_cost`.
    """

    def loss(p):
        costs, status = _member_costs(p, system, controller, x0s, cost, deployment)
        return jnp.mean(costs), status

    (value, status), grads = eqx.filter_value_and_grad(loss, has_aux=True)(params)
    return value, status, grads


@jit
def _adam_step(params, opt_state, grads, optimizer):
    # optax mixes int32 step counts with floats; allow that under strict promotion.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state


@dataclasses.dataclass
class TuningResult:
    """What `tune` returns and writes to ``tuning.json``.

    **Fields:**

    - `cost`: the cost definition (`TuningCost` and batch sizes).
    - `initial_gains`, `final_gains`: their diagonals (or matrices).
    - `loss_history`: the training cost per step.
    - `heldout`: J on the held-out batch, before and after.
    - `wall_time_s`, `steps`, `seed`.
    - `optimizer`: how the gains were trained: ``{"name": "adam", "learning_rate": ...}``
      (``"name": "custom"`` for a given optax transformation) and the `parameterization`.
    - `params`: the final `PositiveGains`.
    """

    cost: dict
    initial_gains: dict
    final_gains: dict
    loss_history: list
    heldout: dict
    wall_time_s: float
    steps: int
    seed: int
    optimizer: dict
    params: PositiveGains = dataclasses.field(repr=False)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("params")
        return d


#: The checkpoint: ONE file, replaced atomically, so a kill leaves the old one or the new
#: one. Its first line names the format, its second is JSON metadata (the run's
#: configuration, the step, the loss history, the length and SHA-256 of the rest), and
#: the rest is the ``eqx.tree_serialise_leaves`` bytes of ``(params, opt_state)``.
CHECKPOINT_NAME = "checkpoint.eqx"
_MAGIC = b"phadapt-tuning-checkpoint 2\n"


def checkpoint_path(directory) -> pathlib.Path:
    return pathlib.Path(directory) / CHECKPOINT_NAME


def _save_checkpoint(directory, params, opt_state, history, step, meta):
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, (params, opt_state))
    payload = buffer.getvalue()
    header = {
        **meta,
        "step": step,
        "loss_history": history,
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
    }
    line = json.dumps(json_safe(header), allow_nan=False).encode() + b"\n"
    write_atomic(checkpoint_path(directory), lambda f: f.write(_MAGIC + line + payload))


def _read_checkpoint(path: pathlib.Path):
    """``(header, payload)`` of a checkpoint file, verified; ValueError naming the file."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"Cannot read the checkpoint {path}: {err}.") from None
    if not data.startswith(_MAGIC):
        raise ValueError(
            f"{path} is not a phadapt tuning checkpoint (or was written by another version);"
            " start a new run (drop --resume) or pass --overwrite."
        )
    line, _, payload = data[len(_MAGIC) :].partition(b"\n")
    try:
        header = json.loads(line)
    except ValueError as err:
        raise ValueError(f"The checkpoint {path} is corrupt (metadata: {err}).") from None
    complete = (
        isinstance(header, dict)
        and header.get("payload_bytes") == len(payload)
        and header.get("payload_sha256") == hashlib.sha256(payload).hexdigest()
        and isinstance(header.get("loss_history"), list)
        and header.get("step") == len(header["loss_history"])
    )
    if not complete:
        raise ValueError(
            f"The checkpoint {path} is corrupt or incomplete (its length, checksum or step "
            "does not match its metadata); start a new run."
        )
    return header, payload


def _load_checkpoint(directory, params, opt_state, meta, steps):
    path = checkpoint_path(directory)
    if not path.exists():
        raise ValueError(f"No checkpoint to resume in {directory} (expected {path}).")
    saved, payload = _read_checkpoint(path)
    for key, value in json_safe(meta).items():
        if saved.get(key) != value:
            raise ValueError(
                f"Cannot resume from {path}: it was run with {key}={saved.get(key)!r}, "
                f"this run asks for {value!r}."
            )
    if steps < saved["step"]:
        raise ValueError(
            f"Cannot resume from {path}: it is at step {saved['step']} and this run asks "
            f"for steps={steps}; a resume continues to a count >= {saved['step']}."
        )
    try:
        params, opt_state = eqx.tree_deserialise_leaves(
            io.BytesIO(payload), (params, opt_state)
        )
    except Exception as err:  # equinox/numpy raise several kinds here
        raise ValueError(f"The checkpoint {path} does not fit this run: {err}") from None
    return params, opt_state, saved["loss_history"], saved["step"]


def _diagonals(params: PositiveGains) -> dict:
    """The gains' diagonals without validating them (they may have overflowed)."""
    to = _from_log_diagonal if params.parameterization == "log" else _from_cholesky_raw
    raws = {"kp": params.kp_raw, "kd": params.kd_raw, "ka": params.ka_raw}
    return {n: np.diag(np.asarray(to(r))).tolist() for n, r in raws.items()}


def _failure(step, value, status, params, lr, start_step) -> str:
    status = np.asarray(status)
    failed = status != Status.SUCCESS
    kinds = sorted({Status(int(c)) for c in status[failed]})
    head = f"Step {step}: the training cost is {value} with {int(failed.sum())} of {status.size} failed solves"
    where = f" at gains {_diagonals(params)}"
    if not kinds:
        return f"{head}{where}; lower the learning rate (now {lr})."
    advice = "; ".join(f"{k.name}: {k.advice()}" for k in kinds)
    if step > start_step and Status.NON_FINITE in kinds:
        advice += f"; the Adam steps led to these gains: lower the learning rate (now {lr})"
    return f"{head}{where} ({advice})."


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
    The gradient is ``jax.grad`` through the solve (`batch_cost_and_grad`).

    **Main arguments:**

    - `system`, `controller`: the closed loop; the controller's gains are the start.
    - `steps`: optimizer steps (200).
    - `train_batch`, `heldout_batch`: batch sizes (64, 256).
    - `seed`: the draws.
    - `cost`: a `TuningCost` (default `TuningCost()`).

    **Other arguments:**

    - `learning_rate`: Adam's (0.05); `optimizer`: any optax transformation instead.
    - `parameterization`: ``"log"`` (diagonal gains) or ``"cholesky"`` (full matrices),
      see `PositiveGains`.
    - `checkpoint_dir`, `checkpoint_every`: the parameters, optimizer state and loss
      history are saved every `checkpoint_every` steps as one file (`CHECKPOINT_NAME`,
      replaced atomically, with its step, configuration and checksum inside);
      ``resume=True`` verifies it and continues to `steps` (which must be >= the saved
      step; a larger count continues the run), ending with exactly the result of an
      uninterrupted run of `steps` steps.
    - `deployment`: tune the gains of the sampled-data loop (a `Deployment`; the horizon
      a whole number of samples; gradients through the scan, zero through encoder
      rounding).
    - `progress`: a tqdm bar; `callback`: ``callback(step, J)`` after each step.

    **Returns:** a `TuningResult`; its `heldout` holds the held-out cost before and after
    (None where a member failed) and the counts ``failed_initial``, ``failed_final`` of
    failed held-out members.

    **Raises:** `ValueError` for bad arguments (counts that are not integers, a learning
    rate that is not positive, a `cost` that is not a `TuningCost`, a `seed` that is not
    an integer, an `optimizer` that is not an optax transformation, a `callback` that is
    not callable, a controller built for a system of other sizes) or a checkpoint that is
    corrupt or from another configuration; `RuntimeError` when a training solve fails or
    the gains leave the finite range (the message names the cause: step budget,
    overflow, learning rate).
    """
    _check_tune_arguments(steps, train_batch, heldout_batch, learning_rate, checkpoint_every)
    check_closed_loop(system, controller)
    cost = TuningCost() if cost is None else cost
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    if not is_integer(seed):
        raise ValueError(f"`seed` must be an integer, got {seed!r}.")
    if optimizer is not None and not (
        callable(getattr(optimizer, "init", None))
        and callable(getattr(optimizer, "update", None))
    ):
        raise ValueError(
            f"`optimizer` must be an optax GradientTransformation, got {type(optimizer).__name__}."
        )
    if callback is not None and not callable(callback):
        raise ValueError(
            f"`callback` must be callable(step, J), got {type(callback).__name__}."
        )
    deployment = check_deployment(deployment, [0.0, cost.horizon], system)
    trained_by = (
        {"name": "adam", "learning_rate": float(learning_rate)}
        if optimizer is None
        else {"name": "custom", "learning_rate": None}
    ) | {"parameterization": parameterization}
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
            checkpoint_dir, params, opt_state, meta, steps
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
            raise RuntimeError(_failure(step, value, status, params, learning_rate, 0))
        history.append(value)
        params, opt_state = _adam_step(params, opt_state, grads, optimizer)
        if not all(np.all(np.isfinite(v)) for v in _diagonals(params).values()):
            raise RuntimeError(
                f"Step {step}: the optimizer step took the gains out of the finite range "
                f"({_diagonals(params)}); lower the learning rate (now {learning_rate})."
            )
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(J=f"{value:.4g}")
        if callback is not None:
            callback(step, value)
        done = step + 1
        if checkpoint_dir is not None and (done % checkpoint_every == 0 or done == steps):
            _save_checkpoint(checkpoint_dir, params, opt_state, history, done, meta)
    if checkpoint_dir is not None and start_step == steps and steps > 0:
        _save_checkpoint(checkpoint_dir, params, opt_state, history, steps, meta)

    heldout = _heldout(params0, params, system, controller, x_heldout, cost, deployment)
    return TuningResult(
        cost=cost.describe(train_batch, heldout_batch),
        initial_gains=controller.gains.diagonals(),
        final_gains=_diagonals(params),
        loss_history=history,
        heldout=heldout,
        wall_time_s=time.perf_counter() - start,
        steps=steps,
        seed=seed,
        optimizer=trained_by,
        params=params,
    )


def _check_tune_arguments(steps, train_batch, heldout_batch, learning_rate, checkpoint_every):
    for name, value, least in (
        ("steps", steps, 0),
        ("train_batch", train_batch, 1),
        ("heldout_batch", heldout_batch, 1),
        ("checkpoint_every", checkpoint_every, 1),
    ):
        if not is_integer(value) or value < least:
            raise ValueError(f"`{name}` must be an integer >= {least}, got {value!r}.")
    try:
        lr = float(learning_rate)
    except (TypeError, ValueError):
        raise ValueError(f"`learning_rate` must be a number, got {learning_rate!r}.") from None
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"`learning_rate` must be positive and finite, got {learning_rate}.")


def _heldout(params0, params, system, controller, x_heldout, cost, deployment) -> dict:
    """The held-out cost before and after, with the count of failed members (a cost
    over failed members is None: it is not a number)."""
    out = {}
    for label, p in (("initial", params0), ("final", params)):
        value, status = batch_cost(p, system, controller, x_heldout, cost, deployment)
        failed = int(np.sum(np.asarray(status) != Status.SUCCESS))
        value = float(value)
        out[label] = value if failed == 0 and math.isfinite(value) else None
        out[f"failed_{label}"] = failed
    return out


def _progress(iterable, enabled, **kwargs):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc="tuning", unit="step", **kwargs)
