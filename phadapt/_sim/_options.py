"""How a closed loop is integrated: one `SolverOptions`, passed as ``options=``.

The defaults of each job are named once, in `JOB_DEFAULTS`, and differ for a reason:

- ``"simulate"``: one trajectory whose certificates (the balance (38), the bound (45)) are
  read to ~1e-10, so tight tolerances, and diffrax chooses the first step.
- ``"batch"`` (Monte Carlo, comparisons, sweeps): statistics over many members need each
  final state only to ~1e-6 (benchmarks/README.md checks it against DOP853), and a fixed
  first step keeps the initial step-size probe out of the vmapped solve.
- ``"tuning"``: gradients through the solve, between the two, so that the gradient of the
  discrete solve matches central differences of the cost.
"""

import math
from typing import Any

import diffrax
import equinox as eqx
import jax.numpy as jnp

from .._checks import is_concrete, is_integer


class JobDefaults(eqx.Module):
    """Tolerances, first step and step budget of one kind of job."""

    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    dt0: float | None = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


JOB_DEFAULTS = {
    "simulate": JobDefaults(rtol=1e-8, atol=1e-10, dt0=None, max_steps=200_000),
    "batch": JobDefaults(rtol=1e-6, atol=1e-8, dt0=0.01, max_steps=16_384),
    "tuning": JobDefaults(rtol=1e-7, atol=1e-9, dt0=0.01, max_steps=20_000),
}
"""The defaults of each kind of job, named once: ``{"simulate", "batch", "tuning"}`` to
their ``rtol``, ``atol``, ``dt0`` and ``max_steps``; `solver_options` starts from them.

- ``"simulate"`` (rtol 1e-8, atol 1e-10, dt0 chosen by diffrax, 200,000 steps): one
  trajectory whose certificates (38), (45) are read to ~1e-10.
- ``"batch"`` (1e-6, 1e-8, dt0 0.01, 16,384 steps; Monte Carlo, comparisons, sweeps):
  statistics need each final state to ~1e-6, and a fixed first step keeps the initial
  step-size probe out of the vmapped solve.
- ``"tuning"`` (1e-7, 1e-9, dt0 0.01, 20,000 steps): gradients of the discrete solve
  that match central differences of the cost.
"""


class SolverOptions(eqx.Module):
    """Solver, step-size controller, first step, step budget and adjoint of a solve.

    Build one with `solver_options` (the job's defaults plus your changes) or directly.
    Every solve entry point (`simulate`, `solve`, `monte_carlo`, `compare`, `tune` and
    its baselines, `batch_cost`) takes it as the keyword ``options=``; the tuning path
    keeps the default `adjoint` here and takes its own from ``adjoint=``. The save times
    are not part of it: each entry point takes its own ``ts`` (or ``t1`` and
    ``num_save``).

    **Arguments:**

    - `solver`: a diffrax solver (Tsit5 by default; Tsit5 and Dopri5 steps are unrolled
      in a vmapped Monte Carlo or tuning solve).
    - `stepsize_controller`: ``diffrax.PIDController(rtol, atol)`` or
      ``diffrax.ConstantStepSize()``.
    - `dt0`: the first step (``None``: diffrax picks it; required for constant steps).
    - `max_steps`: the step budget of each solve; a member that needs more fails with
      `Status.MAX_STEPS_REACHED`.
    - `adjoint`: how reverse mode differentiates the solve (default
      ``RecursiveCheckpointAdjoint``: exact gradients of the discrete solve).

    **Raises:** `ValueError` for a `solver`, `stepsize_controller` or `adjoint` that is
    not a diffrax one, a `max_steps` that is not a positive integer, a concrete `dt0`
    that is not positive and finite, or constant steps without `dt0`.
    """

    solver: diffrax.AbstractSolver
    stepsize_controller: diffrax.AbstractStepSizeController
    dt0: Any
    max_steps: int = eqx.field(static=True)
    adjoint: diffrax.AbstractAdjoint

    def __check_init__(self):
        for name, value, kind in (
            ("solver", self.solver, diffrax.AbstractSolver),
            (
                "stepsize_controller",
                self.stepsize_controller,
                diffrax.AbstractStepSizeController,
            ),
            ("adjoint", self.adjoint, diffrax.AbstractAdjoint),
        ):
            if not isinstance(value, kind):
                raise ValueError(
                    f"`{name}` must be a diffrax.{kind.__name__}, got {type(value).__name__}."
                )
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"`max_steps` must be a positive integer, got {self.max_steps!r}.")
        if self.dt0 is not None and is_concrete(self.dt0):
            dt0 = float(self.dt0)
            if not (math.isfinite(dt0) and dt0 > 0):
                raise ValueError(
                    f"The first step `dt0` must be positive and finite, got {dt0}."
                )
        if self.dt0 is None and isinstance(self.stepsize_controller, diffrax.ConstantStepSize):
            raise ValueError("Constant steps need `dt0` (use solver_options(fixed_step=h)).")


_UNSET: Any = object()


def _positive(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a positive number, got {value!r}.") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"`{name}` must be positive and finite, got {value}.")
    return value


def solver_options(
    job: str = "batch",
    *,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    dt0=_UNSET,
    fixed_step: float | None = None,
    max_steps: int | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
) -> SolverOptions:
    """The `SolverOptions` of a job, with any argument given here replacing its default.

    Tsit5 with a PID step-size controller at `rtol`, `atol`; ``fixed_step=h`` selects a
    constant step ``h`` (no error control) instead.

    **Main arguments:**

    - `job`: ``"simulate"``, ``"batch"`` (default) or ``"tuning"``: whose defaults
      (`JOB_DEFAULTS`) to start from.
    - `rtol`, `atol`: the PID controller's tolerances.
    - `fixed_step`: a constant step instead of the PID controller.

    **Other arguments:**

    - `solver`: a diffrax solver (default ``diffrax.Tsit5()``; `ClassicalRK4` for fixed
      steps).
    - `dt0`: the first step (default: the job's; ``None`` lets diffrax choose).
    - `max_steps`: the step budget per solve.
    - `adjoint`: a diffrax adjoint (default ``RecursiveCheckpointAdjoint``).

    **Returns:** a `SolverOptions`.

    **Raises:** `ValueError` for an unknown job, a tolerance, step or budget that is not
    positive, or a `solver` or `adjoint` that is not a diffrax one.
    """
    if job not in JOB_DEFAULTS:
        raise ValueError(f"`job` must be one of {sorted(JOB_DEFAULTS)}, got {job!r}.")
    defaults = JOB_DEFAULTS[job]
    solver = diffrax.Tsit5() if solver is None else solver
    if not isinstance(solver, diffrax.AbstractSolver):
        raise ValueError(f"`solver` must be a diffrax solver, got {type(solver).__name__}.")
    max_steps = defaults.max_steps if max_steps is None else max_steps
    if not is_integer(max_steps) or max_steps < 1:
        raise ValueError(f"`max_steps` must be a positive integer, got {max_steps!r}.")
    max_steps = int(max_steps)  # a NumPy integer too; a static field stays a Python int
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if not isinstance(adjoint, diffrax.AbstractAdjoint):
        raise ValueError(f"`adjoint` must be a diffrax adjoint, got {type(adjoint).__name__}.")
    if fixed_step is not None:
        step = jnp.asarray(_positive("fixed_step", fixed_step), float)
        return SolverOptions(solver, diffrax.ConstantStepSize(), step, max_steps, adjoint)
    rtol = _positive("rtol", defaults.rtol if rtol is None else rtol)
    atol = _positive("atol", defaults.atol if atol is None else atol)
    dt0 = defaults.dt0 if dt0 is _UNSET else dt0
    dt0 = None if dt0 is None else jnp.asarray(_positive("dt0", dt0), float)
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    return SolverOptions(solver, controller, dt0, max_steps, adjoint)
