"""`TuningProblem`: what a tuning run minimizes, on which members and over which numbers,
passed as one ``problem=`` to `tune` and to the gradient-free baselines."""

import equinox as eqx
import jax

from .._checks import is_integer
from .._sim import Deployment, SolverOptions, check_key
from ._cost import TuningCost
from ._options import tuning_options

#: The `parameterization` names a `TuningProblem` takes.
PARAMETERIZATIONS = ("log", "cholesky", "natural")


def _as_cost(cost) -> TuningCost:
    cost = TuningCost() if cost is None else cost
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    return cost


def _as_key(key) -> jax.Array:
    check_key(key)
    return jax.random.key(0) if key is None else key


def _as_deployment(deployment):
    if deployment is not None and not isinstance(deployment, Deployment):
        raise ValueError(
            f"`deployment` must be a phadapt.Deployment or None, got {type(deployment).__name__}."
        )
    return deployment


class TuningProblem(eqx.Module):
    """One tuning problem: the cost, the members it is averaged over, how each closed loop
    is solved and what is tuned. `tune`, `nelder_mead_tune` and `cma_es_tune` take it as
    ``problem=``; with one problem they train on the same members and report the same
    held-out cost, so their results compare.

    **Fields:** each optional.

    - `cost`: a `TuningCost` (``None``: ``TuningCost()``): what is minimized.
    - `train_batch`, `heldout_batch`: the sizes of the training and held-out batches
      (64, 256), drawn from the two halves of ``jax.random.split(key)``.
    - `key`: a ``jax.random.key`` (``None``: ``jax.random.key(0)``): the members, and
      their sensor and disturbance noise under a `deployment`.
    - `options`: how each closed loop is solved, a `SolverOptions` (``None``:
      ``solver_options("tuning")``); its adjoint stays the default one, the gradient's
      mode is `tune`'s ``adjoint=``.
    - `parameterization`: what is tuned (`PARAMETERIZATIONS`): ``"log"`` (the gain
      diagonals, log-transformed), ``"cholesky"`` (full matrices, `PositiveGains`) or
      ``"natural"`` (per-joint natural frequency and damping ratio and an adaptation gain
      per kind of parameter, `NaturalFrequencyGains`).
    - `deployment`: a `Deployment`, or ``None`` for the continuous loop: the training
      solves run its sampled-data loop without the actuator's torque limit (a clipped
      torque has no gradient; the cost's limit penalty stands in), the held-out
      evaluation runs it as given. The horizon must be a whole number of samples.

    **Raises:** `ValueError` for a `cost` that is not a `TuningCost`, batch sizes that are
    not integers >= 1, a `key` that is not a ``jax.random.key``, `options` that are not a
    `SolverOptions` or carry an adjoint of their own, an unknown `parameterization`, or a
    `deployment` that is not one. What depends on the system (the deployment's grid, the
    torque limits' length) is checked when a run starts.
    """

    cost: TuningCost = eqx.field(default=None, converter=_as_cost, static=True)
    train_batch: int = eqx.field(default=64, static=True)
    heldout_batch: int = eqx.field(default=256, static=True)
    key: jax.Array = eqx.field(default=None, converter=_as_key)
    options: SolverOptions = eqx.field(default=None, converter=tuning_options)
    parameterization: str = eqx.field(default="log", static=True)
    deployment: Deployment | None = eqx.field(default=None, converter=_as_deployment)

    def __check_init__(self):
        for name in ("train_batch", "heldout_batch"):
            value = getattr(self, name)
            if not is_integer(value) or value < 1:
                raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}.")
        if self.parameterization not in PARAMETERIZATIONS:
            raise ValueError(
                f"`parameterization` must be one of {PARAMETERIZATIONS}, got "
                f"{self.parameterization!r}."
            )


def as_problem(problem) -> TuningProblem:
    """`problem`, or the default `TuningProblem()` for ``None``."""
    problem = TuningProblem() if problem is None else problem
    if not isinstance(problem, TuningProblem):
        raise ValueError(
            f"`problem` must be a phadapt.TuningProblem, got {type(problem).__name__}."
        )
    return problem
