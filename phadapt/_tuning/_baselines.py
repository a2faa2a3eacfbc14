"""Gradient-free baselines for gain tuning, over the same flattened parameters, the same
members and the same batch cost as `tune`: Nelder-Mead (scipy) and CMA-ES (pycma,
``phadapt[bench]``)."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_integer
from .._controllers import AbstractController
from .._systems import MechanicalSystem
from ._batch_cost import batch_cost, training_deployment
from ._parameters import flat_parameters
from ._problem import TuningProblem
from ._run import TuningResult, prepare_run

#: Where CMA-ES's own random seed comes from: ``fold_in(key, SEARCH_STREAM)``, apart from
#: the members' draws.
SEARCH_STREAM = 0x636D6165


class _Objective:
    """The batch cost of a flat parameter vector, a failed solve scored +inf (a bad point,
    not a crash), with the history ``(evaluations, seconds, best J)`` of every call."""

    def __init__(self, run, system, controller, deployment, max_seconds):
        self.unravel = flat_parameters(run.params0)[1]
        self.args = (system, controller, run.train, run.cost, deployment)
        self.options = run.options
        self.history, self.best, self.best_flat = [], np.inf, None
        self.start, self.max_seconds = time.perf_counter(), max_seconds

    def __call__(self, flat) -> float:
        params = self.unravel(jnp.asarray(flat))
        value, status = batch_cost(params, *self.args, options=self.options)
        value = float(value)
        if not np.isfinite(value) or np.any(np.asarray(status) != 0):
            value = np.inf
        if value < self.best:
            self.best, self.best_flat = value, np.array(flat, float)
        self.history.append(
            (len(self.history) + 1, time.perf_counter() - self.start, self.best)
        )
        return value

    def out_of_time(self) -> bool:
        """Past the wall-time budget (never before the first evaluation)."""
        limit = self.max_seconds
        spent = time.perf_counter() - self.start
        return bool(self.history) and limit is not None and spent >= limit


def _check_budget(max_evals, max_seconds):
    if not (is_integer(max_evals) and max_evals >= 1):
        raise ValueError(f"`max_evals` must be a positive integer, got {max_evals!r}.")
    if max_seconds is not None and not (
        isinstance(max_seconds, int | float) and max_seconds > 0
    ):
        raise ValueError(f"`max_seconds` must be a positive number, got {max_seconds!r}.")


class _OutOfTime(Exception):
    pass


def _objective(system, controller, run, max_seconds) -> _Objective:
    # Training as `tune` trains: the actuator's torque limit off, its penalty on.
    trained_on = training_deployment(run.deployment)
    return _Objective(run, system, controller, trained_on, max_seconds)


def _result(system, controller, run, objective, method, started):
    flat0 = flat_parameters(run.params0)[0]
    best_flat = flat0 if objective.best_flat is None else jnp.asarray(objective.best_flat)
    best = objective.unravel(best_flat)
    return run.result(
        system,
        controller,
        best,
        started=started,
        tuned=best.describe() | {"best_step": _best_evaluation(objective.history)},
        loss_history=[row[2] for row in objective.history],
        steps=len(objective.history),
        optimizer={
            "name": method,
            "learning_rate": None,
            "parameterization": run.problem.parameterization,
            "gradient": None,
        },
        evaluations=[list(row) for row in objective.history],
    )


def _best_evaluation(history) -> int:
    """The evaluation (counted from 1) that met the best cost; 0 for none finite."""
    finite = [row for row in history if np.isfinite(row[2])]
    if not finite:
        return 0
    best = min(row[2] for row in finite)
    return next(row[0] for row in finite if row[2] == best)


def nelder_mead_tune(
    system: MechanicalSystem,
    controller: AbstractController,
    *,
    problem: TuningProblem | None = None,
    max_evals: int = 1000,
    max_seconds: float | None = None,
) -> TuningResult:
    """Minimize `tune`'s batch cost with scipy's Nelder-Mead (adaptive) over the flattened
    parameters: a gradient-free baseline of `tune`. Each evaluation simulates the whole
    training batch once, as one forward pass of a gradient step.

    **Main arguments:** as `tune`: `system`, `controller` (its gains are the start) and
    `problem` (with the same problem, the same training and held-out members as `tune`;
    its deployment is trained without the actuator's torque limit and evaluated with it,
    as `tune` does).

    **Other arguments:** `max_evals`: the budget of cost evaluations (1000);
    `max_seconds`: a wall-time budget (``None``: none), checked before each evaluation.

    **Returns:** a `TuningResult`: `steps` counts the cost evaluations, `loss_history`
    and `evaluations` (rows ``(evaluations, seconds, best J)``) follow the best cost met,
    ``tuned["best_step"]`` is the evaluation that met it, `optimizer` names
    ``"nelder-mead"``; `heldout` as `tune`'s.

    **Raises:** `ValueError` as `tune` for the shared arguments (`problem`), or for a `max_evals`
    that is not a positive integer or a `max_seconds` that is not positive.
    """
    started = time.perf_counter()
    _check_budget(max_evals, max_seconds)
    run = prepare_run(system, controller, problem)
    objective = _objective(system, controller, run, max_seconds)
    flat0 = np.asarray(flat_parameters(run.params0)[0])

    def timed(flat):
        if objective.out_of_time():
            raise _OutOfTime
        return objective(flat)

    import scipy.optimize  # here, not at import: `import phadapt` need not load scipy

    try:
        scipy.optimize.minimize(
            timed,
            flat0,
            method="Nelder-Mead",
            options={"maxfev": max_evals, "xatol": 1e-6, "fatol": 1e-12, "adaptive": True},
        )
    except _OutOfTime:
        pass
    return _result(system, controller, run, objective, "nelder-mead", started)


def cma_es_tune(
    system: MechanicalSystem,
    controller: AbstractController,
    *,
    sigma0: float = 0.3,
    problem: TuningProblem | None = None,
    max_evals: int = 1000,
    max_seconds: float | None = None,
) -> TuningResult:
    """Minimize `tune`'s batch cost with CMA-ES (pycma) over the flattened parameters
    (log-gains or log frequencies, so `sigma0` = 0.3 is a ~30 % first spread).

    **Arguments:** as `nelder_mead_tune`, and `sigma0`, the initial step. CMA-ES's own
    sampling is seeded from ``fold_in(problem.key, SEARCH_STREAM)``.

    **Returns:** a `TuningResult` as `nelder_mead_tune`'s (`optimizer` names
    ``"cma-es"``).

    **Raises:** `ValueError` as `nelder_mead_tune`; `ModuleNotFoundError` naming
    ``pip install "phadapt[bench]"`` when pycma is missing.
    """
    started = time.perf_counter()
    _check_budget(max_evals, max_seconds)
    try:
        import cma
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            'CMA-ES needs pycma: pip install "phadapt[bench]" (or pip install cma).'
        ) from None
    run = prepare_run(system, controller, problem)
    objective = _objective(system, controller, run, max_seconds)
    flat0 = np.asarray(flat_parameters(run.params0)[0], float)
    search_key = jax.random.fold_in(run.key, SEARCH_STREAM)
    seed = int(jax.random.randint(search_key, (), 1, 2**31 - 1))
    options = {"seed": seed, "verbose": -9, "maxfevals": max_evals}
    strategy = cma.CMAEvolutionStrategy(flat0, sigma0, options)
    while not strategy.stop() and len(objective.history) < max_evals:
        candidates = strategy.ask()
        values = []
        for x in candidates:
            if objective.out_of_time() or len(objective.history) >= max_evals:
                break
            values.append(objective(x))
        if len(values) < len(candidates):
            break
        strategy.tell(candidates, values)
    return _result(system, controller, run, objective, "cma-es", started)
