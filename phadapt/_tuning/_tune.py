"""`tune`: the gains trained by gradient descent on the tuning cost (optax), with a
checkpoint to resume from and a held-out evaluation."""

import dataclasses
import math
import pathlib
import time
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._checks import is_integer
from .._compile import jit
from .._controllers import AbstractController
from .._sim import Status, check_closed_loop, check_deployment
from .._systems import MechanicalSystem
from ._checkpoint import closed_loop_identity, load_checkpoint, save_checkpoint
from ._cost import (
    TuningCost,
    batch_cost,
    batch_cost_and_grad,
    batch_cost_parts,
    default_adjoint,
    sample_members,
    training_deployment,
)
from ._parameters import (
    AbstractGainParameters,
    NaturalFrequencyGains,
    PositiveGains,
    all_finite,
    diagonals,
)

#: The `parameterization` names `tune` takes.
PARAMETERIZATIONS = ("log", "cholesky", "natural")


#: Updates that led to a failed training solve are taken back, each time at half the
#: length, at most this many times in a run; then the run stops with the best gains.
MAX_REJECTED_STEPS = 5


@jit
def _adam_step(params, opt_state, grads, optimizer, scale):
    # optax mixes int32 step counts with floats; allow that under strict promotion.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        updates = jax.tree.map(lambda u: scale * u, updates)
    return eqx.apply_updates(params, updates), opt_state


@dataclasses.dataclass
class TuningResult:
    """What `tune` returns and writes to ``tuning.json``.

    **Fields:**

    - `cost`: the cost definition (`TuningCost` and batch sizes).
    - `initial_gains`, `final_gains`: their diagonals (``{kp, kd, ka}``, what
      `phadapt.Gains.diagonal` takes); the final gains are those of the lowest training
      cost met, not the last iterate.
    - `tuned`: what was tuned, by name (`AbstractGainParameters.describe`), at the end.
    - `loss_history`: the training cost per step.
    - `heldout`: J on the held-out batch, before and after, and its parts.
    - `wall_time_s`, `steps`, `seed`.
    - `stopped`: ``None``, or why the run ended before `steps` (`MAX_REJECTED_STEPS`
      updates taken back); the gains are then the best met until there.
    - `optimizer`: how the gains were trained: ``{"name": "adam", "learning_rate": ...}``
      (``"name": "custom"`` for a given optax transformation), the `parameterization`
      and the `gradient` (``"forward"`` or ``"reverse"`` mode).
    - `params`: the tuned parameters (a `PositiveGains` or `NaturalFrequencyGains`): those
      of the lowest training cost met, the last update's included (``tuned["best_step"]``:
      the step whose gains they are, `steps` for the last update's).
    """

    cost: dict
    initial_gains: dict
    final_gains: dict
    tuned: dict
    loss_history: list
    heldout: dict
    wall_time_s: float
    steps: int
    seed: int
    optimizer: dict
    params: AbstractGainParameters = dataclasses.field(repr=False)
    stopped: str | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("params")
        return d


def start_parameters(system, controller, parameterization: str) -> AbstractGainParameters:
    """The controller's gains in the chosen `parameterization` (`PARAMETERIZATIONS`):
    ``"log"``/``"cholesky"`` a `PositiveGains`, ``"natural"`` a `NaturalFrequencyGains`
    about the desired motion's start."""
    if parameterization == "natural":
        q0 = controller.trajectory.derivatives(0.0)[0]
        return NaturalFrequencyGains.from_gains(controller.gains, system, q0)
    if parameterization not in PARAMETERIZATIONS:
        raise ValueError(
            f"`parameterization` must be one of {PARAMETERIZATIONS}, got {parameterization!r}."
        )
    return PositiveGains.from_gains(controller.gains, parameterization)


def _failure(step, value, status, params, lr) -> str:
    status = np.asarray(status)
    failed = status != Status.SUCCESS
    kinds = sorted({Status(int(c)) for c in status[failed]})
    head = f"Step {step}: the training cost is {value} with {int(failed.sum())} of {status.size} failed solves"
    where = f" at gains {diagonals(params)}"
    if not kinds:
        return f"{head}{where}; lower the learning rate (now {lr})."
    advice = "; ".join(f"{k.name}: {k.advice()}" for k in kinds)
    if step > 0 and Status.NON_FINITE in kinds:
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
    adjoint: diffrax.AbstractAdjoint | None = None,
    optimizer: optax.GradientTransformation | None = None,
    checkpoint_dir=None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    deployment=None,
) -> TuningResult:
    """Tune the gains of `controller` (any law: `AdaptivePH`, `SlotineLi`, ...) by
    gradient descent on `cost` (Adam by default).

    The training batch and the held-out batch are drawn from `seed` (disjoint keys).

    **Main arguments:**

    - `system`, `controller`: the closed loop; the controller's gains are the start.
    - `steps`: optimizer steps (200).
    - `train_batch`, `heldout_batch`: batch sizes (64, 256).
    - `seed`: the draws.
    - `cost`: a `TuningCost` (default `TuningCost()`).
    - `parameterization`: what is tuned: ``"log"`` (the diagonals, log-transformed),
      ``"cholesky"`` (full matrices, `PositiveGains`) or ``"natural"`` (per-joint
      natural frequency and damping ratio and an adaptation gain per kind of parameter,
      `NaturalFrequencyGains`).

    **Other arguments:**

    - `learning_rate`: Adam's (0.05); `optimizer`: any optax transformation instead.
    - `adjoint`: how the gradient goes through the solve: ``diffrax.ForwardMode()``,
      another diffrax adjoint for reverse mode, or ``None`` (`default_adjoint`).
    - `checkpoint_dir`, `checkpoint_every`: the parameters, optimizer state and loss
      history are saved every `checkpoint_every` steps as one file (`CHECKPOINT_NAME`,
      replaced atomically, with its step, configuration, the closed loop's identity and
      a checksum inside); ``resume=True`` verifies it and continues to `steps` (which
      must be >= the saved step), ending with exactly the result of an uninterrupted run.
    - `deployment`: a `Deployment`: the training solves run its sampled-data loop
      without the actuator's torque limit (a clipped torque has no gradient: the cost's
      limit penalty stands in), the held-out evaluation runs it as given. The horizon
      must be a whole number of samples; gradients pass through the scan, zero through
      encoder rounding.
    - `progress`: a tqdm bar (step, training J);
      `callback`: ``callback(step, J)`` after each step.

    **Returns:** a `TuningResult`; its `heldout` holds the held-out cost before and after
    (None where a member failed), its parts and the counts ``failed_initial``,
    ``failed_final`` of failed held-out members.

    **Raises:** `ValueError` for bad arguments (counts that are not integers, a learning
    rate that is not positive, a `cost` that is not a `TuningCost`, a `seed` that is not
    an integer, an unknown `parameterization`, an `optimizer` that is not an optax
    transformation, a `callback` that is not callable, a controller built for a system of
    other sizes) or a checkpoint that is corrupt or from another configuration;
    `RuntimeError` when a training solve fails at the start gains or the gains leave the
    finite range (the message names the cause: step budget, overflow, learning rate). An
    update after which a training solve fails is taken back and taken again at half the
    length; after `MAX_REJECTED_STEPS` of them the run stops with the best gains met
    (`TuningResult.stopped` says so).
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
    if cost.torque_limits is not None and len(cost.torque_limits) not in (1, system.dof):
        raise ValueError(
            f"`torque_limits` of the cost must be one per joint ({system.dof}), got "
            f"{len(cost.torque_limits)}."
        )
    deployment = check_deployment(deployment, np.asarray(cost.save_times(deployment)), system)
    params0 = start_parameters(system, controller, parameterization)
    adjoint = default_adjoint(system, params0) if adjoint is None else adjoint
    if not isinstance(adjoint, diffrax.AbstractAdjoint):
        raise ValueError(f"`adjoint` must be a diffrax adjoint, got {type(adjoint).__name__}.")
    gradient = "forward" if isinstance(adjoint, diffrax.ForwardMode) else "reverse"
    trained_by = (
        {"name": "adam", "learning_rate": float(learning_rate)}
        if optimizer is None
        else {"name": "custom", "learning_rate": None}
    ) | {"parameterization": parameterization, "gradient": gradient}
    optimizer = optax.adam(learning_rate) if optimizer is None else optimizer
    key_train, key_heldout = jax.random.split(jax.random.key(seed))
    train = sample_members(system, controller, cost, train_batch, key_train)
    heldout_members = sample_members(system, controller, cost, heldout_batch, key_heldout)
    params, opt_state = params0, optimizer.init(eqx.filter(params0, eqx.is_array))
    best = params0  # the parameters of the lowest training cost met
    retreat = _Retreat(params0, opt_state, params0, 1.0, 0)
    meta = {
        "seed": seed,
        "train_batch": train_batch,
        "learning_rate": learning_rate,
        "parameterization": parameterization,
        "gradient": gradient,
        "cost": cost.identity(),
        "deployment": None if deployment is None else repr(deployment),
        "closed_loop": closed_loop_identity(system, controller),
    }
    history, start_step = [], 0
    if resume:
        if checkpoint_dir is None:
            raise ValueError("`resume=True` needs `checkpoint_dir`.")
        (params, best, retreat), opt_state, history, start_step = load_checkpoint(
            checkpoint_dir, (params, best, retreat), opt_state, meta, steps
        )
    if checkpoint_dir is not None:
        pathlib.Path(checkpoint_dir).mkdir(parents=True, exist_ok=True)

    trained_on = training_deployment(deployment)
    start = time.perf_counter()
    bar = _progress(progress, initial=start_step, total=steps)
    step, stopped = start_step, None
    while step < steps:
        value, status, grads = batch_cost_and_grad(
            params, system, controller, train, cost, trained_on, adjoint=adjoint
        )
        value = float(value)
        if not np.isfinite(value) or np.any(np.asarray(status) != 0):
            if step == 0:
                raise RuntimeError(_failure(step, value, status, params, learning_rate))
            if retreat.rejected >= MAX_REJECTED_STEPS:
                stopped = (
                    f"stopped at step {step} of {steps}: {MAX_REJECTED_STEPS} updates "
                    "taken back; " + _failure(step, value, status, params, learning_rate)
                )
                break
            # The last update led here (off a stability cliff, say): take it back and
            # take it again at half the length.
            retreat = retreat.halved()
            params, opt_state = _adam_step(
                retreat.params, retreat.opt_state, retreat.grads, optimizer, retreat.scale
            )
            continue
        if not history or value < min(history):
            best = params
        history.append(value)
        retreat = _Retreat(params, opt_state, grads, retreat.scale, retreat.rejected)
        params, opt_state = _adam_step(params, opt_state, grads, optimizer, retreat.scale)
        if not all_finite(params):
            raise RuntimeError(
                f"Step {step}: the optimizer step took the gains out of the finite range "
                f"({diagonals(params)}); lower the learning rate (now {learning_rate})."
            )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(J=f"{value:.4g}")
        if callback is not None:
            callback(step, value)
        step += 1
        if checkpoint_dir is not None and (step % checkpoint_every == 0 or step == steps):
            state = ((params, best, retreat), opt_state)
            save_checkpoint(checkpoint_dir, *state, history, step, meta)
    if bar is not None:
        bar.close()
    if checkpoint_dir is not None and start_step == steps and steps > 0:
        save_checkpoint(
            checkpoint_dir, (params, best, retreat), opt_state, history, steps, meta
        )

    best_step = int(np.argmin(history)) if history else 0
    if history and stopped is None:  # the last update's gains are not evaluated yet
        last, status = batch_cost(params, system, controller, train, cost, trained_on)
        if np.all(np.asarray(status) == Status.SUCCESS) and float(last) < min(history):
            best, best_step = params, steps
    heldout = heldout_costs(
        {"initial": params0, "final": best},
        system,
        controller,
        heldout_members,
        cost,
        deployment,
    )
    return TuningResult(
        cost=cost.describe(train_batch, heldout_batch),
        initial_gains=controller.gains.diagonals(),
        final_gains=diagonals(best),
        tuned=best.describe() | {"best_step": best_step},
        loss_history=history,
        heldout=heldout,
        wall_time_s=time.perf_counter() - start,
        steps=steps,
        seed=seed,
        optimizer=trained_by,
        params=best,
        stopped=stopped,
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


def heldout_costs(labelled, system, controller, members, cost, deployment) -> dict:
    """The cost of each ``{label: params}`` on `members`, with its parts (means over the
    members) and the count of failed members: a cost over failed members is None, not a
    number."""
    out = {}
    for label, params in labelled.items():
        value, parts = batch_cost_parts(params, system, controller, members, cost, deployment)
        failed = int(np.sum(np.asarray(parts.status) != Status.SUCCESS))
        value = float(value)
        ok = failed == 0 and math.isfinite(value)
        out[label] = value if ok else None
        out[f"failed_{label}"] = failed
        if ok:
            out[f"parts_{label}"] = {
                "tracking": float(np.mean(parts.tracking)),
                "effort": float(np.mean(parts.effort)),
                "penalty": float(np.mean(parts.penalty)),
                "peak_torque_ratio": _finite_or_none(np.max(parts.peak_torque_ratio)),
                "saturation": float(np.mean(parts.saturation)),
            }
    return out


def _finite_or_none(value):
    value = float(value)
    return value if math.isfinite(value) else None


class _Retreat(eqx.Module):
    """Where the last good step stood (its parameters, optimizer state and gradient), the
    length of the updates (halved at each taken-back step) and how many were taken back."""

    params: AbstractGainParameters
    opt_state: object
    grads: AbstractGainParameters
    scale: object
    rejected: object

    def __init__(self, params, opt_state, grads, scale, rejected):
        self.params, self.opt_state, self.grads = params, opt_state, grads
        self.scale = jnp.asarray(scale, float)
        self.rejected = jnp.asarray(rejected, jnp.int32)

    def halved(self) -> "_Retreat":
        return _Retreat(
            self.params, self.opt_state, self.grads, 0.5 * self.scale, self.rejected + 1
        )


def _progress(enabled, **kwargs):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(desc="tuning", unit="step", **kwargs)
