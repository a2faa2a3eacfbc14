"""What every tuning run shares, gradient or not: its checked problem and members
(`prepare_run`), the start parameters, the held-out evaluation and the `TuningResult`."""

import dataclasses
import math
import time

import equinox as eqx
import jax
import numpy as np

from .._batch import key_json
from .._controllers import AbstractController
from .._sim import (
    Deployment,
    SolverOptions,
    Status,
    check_closed_loop,
    check_deployment,
)
from .._systems import MechanicalSystem
from ._batch_cost import batch_cost_parts
from ._cost import TuningCost
from ._members import TuningMembers, sample_members
from ._parameters import (
    AbstractGainParameters,
    NaturalFrequencyGains,
    PositiveGains,
    diagonals,
)
from ._problem import PARAMETERIZATIONS, TuningProblem, as_problem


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
    """The checked inputs of one tuning run (`prepare_run`): its problem, start
    parameters and members."""

    problem: TuningProblem
    params0: AbstractGainParameters
    train: TuningMembers
    heldout: TuningMembers

    @property
    def cost(self) -> TuningCost:
        return self.problem.cost

    @property
    def options(self) -> SolverOptions:
        return self.problem.options

    @property
    def key(self) -> jax.Array:
        return self.problem.key

    @property
    def deployment(self) -> Deployment | None:
        return self.problem.deployment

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
    system: MechanicalSystem, controller: AbstractController, problem: TuningProblem | None
) -> PreparedRun:
    """Check `problem` (``None``: ``TuningProblem()``) against the closed loop and draw its
    members: the training and held-out batches from the two halves of
    ``jax.random.split(problem.key)``, so `tune` and the baselines with one problem train
    on one batch."""
    problem = as_problem(problem)
    check_closed_loop(system, controller)
    cost = problem.cost
    if cost.torque_limits is not None and len(cost.torque_limits) not in (1, system.dof):
        raise ValueError(
            f"`torque_limits` of the cost must be one per joint ({system.dof}), got "
            f"{len(cost.torque_limits)}."
        )
    grid = np.asarray(cost.save_times(problem.deployment))
    problem = eqx.tree_at(
        lambda p: p.deployment,
        problem,
        check_deployment(problem.deployment, grid, system),
        is_leaf=lambda x: x is None,
    )
    params0 = start_parameters(system, controller, problem.parameterization)
    key_train, key_heldout = jax.random.split(problem.key)
    return PreparedRun(
        problem=problem,
        params0=params0,
        train=sample_members(system, controller, cost, problem.train_batch, key_train),
        heldout=sample_members(system, controller, cost, problem.heldout_batch, key_heldout),
    )
