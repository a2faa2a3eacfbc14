"""`tune`: the gains trained by gradient descent on the tuning cost (optax), with a
checkpoint to resume from and a held-out evaluation."""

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

from .._batch import identity, key_json
from .._checks import is_integer
from .._compile import jit
from .._controllers import AbstractController
from .._sim import Status
from .._systems import MechanicalSystem
from ._batch_cost import (
    batch_cost,
    batch_cost_and_grad,
    default_adjoint,
    training_deployment,
)
from ._checkpoint import closed_loop_identity, load_checkpoint, save_checkpoint
from ._options import options_identity
from ._parameters import (
    AbstractGainParameters,
    all_finite,
    diagonals,
)
from ._problem import TuningProblem
from ._run import TuningResult, prepare_run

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
    problem: TuningProblem | None = None,
    steps: int = 200,
    learning_rate: float = 0.05,
    adjoint: diffrax.AbstractAdjoint | None = None,
    optimizer: optax.GradientTransformation | None = None,
    checkpoint_dir=None,
    checkpoint_every: int = 10,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
) -> TuningResult:
    """Tune the gains of `controller` (any law: `AdaptivePH`, `SlotineLi`, ...) by
    gradient descent on the cost of `problem` (Adam by default).

    **Main arguments:**

    - `system`, `controller`: the closed loop; the controller's gains are the start.
    - `problem`: a `TuningProblem` (``None``: ``TuningProblem()``): the cost, the training
      and held-out batches and their key, the solver options, what is tuned and the
      deployment.
    - `steps`: optimizer steps (200).

    **Other arguments:**

    - `learning_rate`: Adam's (0.05); `optimizer`: any optax transformation instead.
    - `adjoint`: how the gradient goes through the solve: ``diffrax.ForwardMode()``
      (forward sensitivities under the step control of the problem's `options`), another
      diffrax adjoint for reverse mode, or ``None`` (`default_adjoint`).
    - `checkpoint_dir`, `checkpoint_every`: the parameters, optimizer state and loss
      history are saved every `checkpoint_every` steps as one file (`CHECKPOINT_NAME`,
      replaced atomically, with its step, configuration, the closed loop's identity and
      a checksum inside); ``resume=True`` verifies it (the same problem, ...) and
      continues to `steps` (which must be >= the saved step), ending with exactly the
      result of an uninterrupted run.
    - `progress`: a tqdm bar (step, training J);
      `callback`: ``callback(step, J)`` after each step.

    Under a `deployment`, gradients pass through the sampled loop's scan (zero through
    encoder rounding).

    **Returns:** a `TuningResult`; its `heldout` holds the held-out cost before and after
    (None where a member failed), its parts and the counts ``failed_initial``,
    ``failed_final`` of failed held-out members.

    **Raises:** `ValueError` for bad arguments (counts that are not integers, a learning
    rate that is not positive, a `problem` that is not a `TuningProblem` or does not fit
    the system, an `optimizer` that is not an optax transformation, a `callback` that is
    not callable, a controller built for a system of other sizes) or a checkpoint that is
    corrupt or from another configuration; `RuntimeError` when a training solve fails at
    the start gains or the gains leave the finite range (the message names the cause: step
    budget, overflow, learning rate). An update after which a training solve fails is
    taken back and taken again at half the length; after `MAX_REJECTED_STEPS` of them the
    run stops with the best gains met (`TuningResult.stopped` says so).
    """
    _check_tune_arguments(steps, learning_rate, checkpoint_every)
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
    run = prepare_run(system, controller, problem)
    cost, deployment, params0, train = run.cost, run.deployment, run.params0, run.train
    options, parameterization = run.options, run.problem.parameterization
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
    params, opt_state = params0, optimizer.init(eqx.filter(params0, eqx.is_array))
    best = params0  # the parameters of the lowest training cost met
    retreat = _Retreat(params0, opt_state, params0, 1.0, 0)
    meta = checkpoint_identity(run, system, controller) | {
        "learning_rate": learning_rate,
        "gradient": gradient,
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
            params,
            system,
            controller,
            train,
            cost,
            trained_on,
            options=options,
            adjoint=adjoint,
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
        last, status = batch_cost(
            params, system, controller, train, cost, trained_on, options=options
        )
        if np.all(np.asarray(status) == Status.SUCCESS) and float(last) < min(history):
            best, best_step = params, steps
    return run.result(
        system,
        controller,
        best,
        tuned=best.describe() | {"best_step": best_step},
        loss_history=history,
        started=start,
        steps=steps,
        optimizer=trained_by,
        stopped=stopped,
    )


def checkpoint_identity(run, system, controller) -> dict:
    """What a checkpoint must match to be resumed, from the run's problem: the key, the
    training batch's size, what is tuned, the cost, the solver options and the deployment
    (each whole: `identity`) and the closed loop. The held-out batch is not part of it: it
    is evaluated after the descent."""
    problem = run.problem
    return {
        "key": key_json(problem.key),
        "train_batch": problem.train_batch,
        "parameterization": problem.parameterization,
        "cost": problem.cost.identity(),
        **options_identity(problem.options),
        "solver_options": identity(problem.options),
        "deployment": identity(problem.deployment),
        "closed_loop": closed_loop_identity(system, controller),
    }


def _check_tune_arguments(steps, learning_rate, checkpoint_every):
    for name, value, least in (("steps", steps, 0), ("checkpoint_every", checkpoint_every, 1)):
        if not is_integer(value) or value < least:
            raise ValueError(f"`{name}` must be an integer >= {least}, got {value!r}.")
    try:
        lr = float(learning_rate)
    except (TypeError, ValueError):
        raise ValueError(f"`learning_rate` must be a number, got {learning_rate!r}.") from None
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"`learning_rate` must be positive and finite, got {learning_rate}.")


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
