"""Gradient-free baselines for gain tuning, over the same flattened parameters and the
same batch cost as `tune`: Nelder-Mead (scipy) and CMA-ES (pycma, ``phadapt[bench]``)."""

import time

import jax.numpy as jnp
import numpy as np

from .._checks import is_integer
from ._cost import as_members, batch_cost
from ._parameters import AbstractGainParameters, flat_parameters


class _Objective:
    """The batch cost of a flat parameter vector, a failed solve scored +inf (a bad point,
    not a crash), with the history ``(evaluations, seconds, best J)`` of every call."""

    def __init__(self, params0, system, controller, members, cost, deployment, max_seconds):
        self.unravel = flat_parameters(params0)[1]
        self.args = (system, controller, members, cost, deployment)
        self.history, self.best, self.best_flat = [], np.inf, None
        self.start, self.max_seconds = time.perf_counter(), max_seconds

    def __call__(self, flat) -> float:
        value, status = batch_cost(self.unravel(jnp.asarray(flat)), *self.args)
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


def _check(params0, max_evals, max_seconds):
    if not isinstance(params0, AbstractGainParameters):
        raise ValueError(
            f"`params0` must be a PositiveGains or NaturalFrequencyGains, got "
            f"{type(params0).__name__}."
        )
    if not (is_integer(max_evals) and max_evals >= 1):
        raise ValueError(f"`max_evals` must be a positive integer, got {max_evals!r}.")
    if max_seconds is not None and not (
        isinstance(max_seconds, int | float) and max_seconds > 0
    ):
        raise ValueError(f"`max_seconds` must be a positive number, got {max_seconds!r}.")


class _OutOfTime(Exception):
    pass


def nelder_mead_tune(
    params0, system, controller, x0s, cost, max_evals: int, *, max_seconds=None, deployment=None
):
    """Minimize the same batch cost with scipy's Nelder-Mead (adaptive) over the flattened
    parameters: a gradient-free baseline of `tune`. Each evaluation simulates the whole
    batch once, as one forward pass of a gradient step.

    **Arguments:**

    - `params0`: the start, a `PositiveGains` or `NaturalFrequencyGains`.
    - `system`, `controller`, `x0s`, `cost`, `deployment`: as `batch_cost` (`x0s` the
      members: a `TuningMembers` or flat initial states).
    - `max_evals`: the budget of cost evaluations; `max_seconds`: a wall-time budget.

    **Returns:** ``(params, history)``: the best parameters met; `history` has one
    ``(evaluations, seconds, best J)`` row per cost evaluation.

    **Raises:** `ValueError` for `params0` of another type, a `max_evals` that is not a
    positive integer, a `max_seconds` that is not positive, or members that do not fit
    this closed loop (`batch_cost`).
    """
    _check(params0, max_evals, max_seconds)
    members = as_members(system, controller, x0s)
    objective = _Objective(params0, system, controller, members, cost, deployment, max_seconds)
    flat0 = np.asarray(flat_parameters(params0)[0])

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
    best = flat0 if objective.best_flat is None else objective.best_flat
    return objective.unravel(jnp.asarray(best)), objective.history


def cma_es_tune(
    params0,
    system,
    controller,
    x0s,
    cost,
    max_evals: int,
    *,
    max_seconds=None,
    sigma0: float = 0.3,
    seed: int = 0,
    deployment=None,
):
    """Minimize the same batch cost with CMA-ES (pycma) over the flattened parameters
    (log-gains or log frequencies, so `sigma0` = 0.3 is a ~30 % first spread).

    **Arguments:** as `nelder_mead_tune`, and `sigma0` (the initial step) and `seed`.

    **Returns:** ``(params, history)`` as `nelder_mead_tune`.

    **Raises:** `ValueError` as `nelder_mead_tune`; `ModuleNotFoundError` naming
    ``pip install "phadapt[bench]"`` when pycma is missing.
    """
    _check(params0, max_evals, max_seconds)
    try:
        import cma
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            'CMA-ES needs pycma: pip install "phadapt[bench]" (or pip install cma).'
        ) from None
    members = as_members(system, controller, x0s)
    objective = _Objective(params0, system, controller, members, cost, deployment, max_seconds)
    flat0 = np.asarray(flat_parameters(params0)[0], float)
    options = {"seed": int(seed) + 1, "verbose": -9, "maxfevals": max_evals}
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
    best = flat0 if objective.best_flat is None else objective.best_flat
    return objective.unravel(jnp.asarray(best)), objective.history
