"""What every tuning run shares, gradient or not: its checked arguments and members
(`prepare_run`), the start parameters, the held-out evaluation and the `TuningResult`."""

import dataclasses
import math
import time

import equinox as eqx
import jax
import numpy as np

from .._batch import key_json
from .._checks import is_integer
from .._controllers import AbstractController
from .._sim import (
    Deployment,
    SolverOptions,
    Status,
    check_closed_loop,
    check_deployment,
    check_key,
)
from .._systems import MechanicalSystem
from ._batch_cost import batch_cost_parts
from ._cost import TuningCost
from ._members import TuningMembers, sample_members
from ._options import tuning_options
from ._parameters import (
    AbstractGainParameters,
    NaturalFrequencyGains,
    PositiveGains,
    diagonals,
)

#: The `parameterization` names `tune` and the baselines take.
PARAMETERIZATIONS = ("log", "cholesky", "natural")


@dataclasses.dataclass
class TuningResult:
    """What `tune`, `nelder_mead_tune` and `cma_es_tune` return (``tuning.json`` holds
    `tune`'s); the baselines fill the fields as noted.

    **Fields:**

    - `cost`: the cost definition (`TuningCost` and batch sizes) and the solver that
      solved it (`SolverOptions`, in words).
    - `initial_gains`, `final_gains`: their diagonals (``{kp, kd, ka}``, what
      `phadapt.Gains.diagonal` takes); the final gains are those of the lowest training
      cost met, not the last iterate.
    - `tuned`: what was tuned, by name (`AbstractGainParameters.describe`), at the end.
    - `loss_history`: the training cost per step (baselines: the best training cost met
      after each cost evaluation).
    - `heldout`: J on the held-out batch, before and after, and its parts.
    - `wall_time_s`: the search, compile included, and the held-out evaluation.
    - `steps`: optimizer steps (baselines: cost evaluations).
    - `key`: the key's data (``jax.random.key_data``), the draws' identity in JSON.
    - `stopped`: ``None``, or why the run ended before `steps` (`MAX_REJECTED_STEPS`
      updates taken back); the gains are then the best met until there (baselines:
      always ``None``; a spent budget is their normal end).
    - `optimizer`: how the gains were trained: ``{"name": "adam", "learning_rate": ...}``
      (``"name": "custom"`` for a given optax transformation; ``"nelder-mead"``,
      ``"cma-es"``), the `parameterization` and the `gradient` (``"forward"`` or
      ``"reverse"`` mode; ``None`` for the baselines).
    - `evaluations`: baselines only (``None`` for `tune`): one ``(evaluations, seconds,
      best J)`` row per cost evaluation (`phadapt.plot.plot_tuning_loss`).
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
    key: list
    optimizer: dict
    params: AbstractGainParameters = dataclasses.field(repr=False)
    stopped: str | None = None
    evaluations: list | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("params")
        if d["evaluations"] is None:
            d.pop("evaluations")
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


def heldout_costs(
    labelled, system, controller, members, cost, deployment, options=None
) -> dict:
    """The cost of each ``{label: params}`` on `members` solved with `options`
    (`batch_cost`), with its parts (means over the members) and the count of failed
    members: a cost over failed members is None, not a number."""
    out = {}
    for label, params in labelled.items():
        value, parts = batch_cost_parts(
            params, system, controller, members, cost, deployment, options=options
        )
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


class PreparedRun(eqx.Module):
    """The checked inputs of one tuning run (`prepare_run`)."""

    cost: TuningCost = eqx.field(static=True)
    options: SolverOptions
    key: jax.Array
    deployment: Deployment | None
    params0: AbstractGainParameters
    train: TuningMembers
    heldout: TuningMembers

    def result(self, system, controller, best, *, started: float, **fields) -> TuningResult:
        """The `TuningResult` of the best parameters met, evaluated on the held-out batch;
        its wall time runs from `started` (``time.perf_counter``) to the end of that
        evaluation (`fields`: those that depend on the search)."""
        heldout = heldout_costs(
            {"initial": self.params0, "final": best},
            system,
            controller,
            self.heldout,
            self.cost,
            self.deployment,
            self.options,
        )
        return TuningResult(
            cost=self.cost.describe(self.train.size, self.heldout.size, self.options),
            initial_gains=controller.gains.diagonals(),
            final_gains=diagonals(best),
            heldout=heldout,
            key=key_json(self.key),
            wall_time_s=time.perf_counter() - started,
            params=best,
            **fields,
        )


def prepare_run(
    system: MechanicalSystem,
    controller: AbstractController,
    *,
    cost: TuningCost | None,
    options: SolverOptions | None,
    key: jax.Array | None,
    train_batch: int,
    heldout_batch: int,
    parameterization: str,
    deployment: Deployment | None,
) -> PreparedRun:
    """Check what every tuning run takes and draw its members: the training and held-out
    batches from the two halves of ``jax.random.split(key)`` (``None``:
    ``jax.random.key(0)``), so `tune` and the baselines with one key train on one batch;
    `options` checked by `tuning_options` (``None``: ``solver_options("tuning")``)."""
    for name, value in (("train_batch", train_batch), ("heldout_batch", heldout_batch)):
        if not is_integer(value) or value < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}.")
    check_closed_loop(system, controller)
    cost = TuningCost() if cost is None else cost
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    options = tuning_options(options)
    check_key(key)
    key = jax.random.key(0) if key is None else key
    if cost.torque_limits is not None and len(cost.torque_limits) not in (1, system.dof):
        raise ValueError(
            f"`torque_limits` of the cost must be one per joint ({system.dof}), got "
            f"{len(cost.torque_limits)}."
        )
    deployment = check_deployment(deployment, np.asarray(cost.save_times(deployment)), system)
    params0 = start_parameters(system, controller, parameterization)
    key_train, key_heldout = jax.random.split(key)
    return PreparedRun(
        cost=cost,
        options=options,
        key=key,
        deployment=deployment,
        params0=params0,
        train=sample_members(system, controller, cost, train_batch, key_train),
        heldout=sample_members(system, controller, cost, heldout_batch, key_heldout),
    )
