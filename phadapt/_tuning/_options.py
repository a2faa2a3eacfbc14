"""How the tuning solves are integrated: a `SolverOptions` passed as ``options=``, as to
every other job, checked once, described in each result and part of a checkpoint's
identity."""

import diffrax

from .._sim import SolverOptions, solver_options


def tuning_options(options: SolverOptions | None) -> SolverOptions:
    """`options`, or ``solver_options("tuning")`` for ``None``, checked for the tuning path.

    The gradient's mode has one home, the ``adjoint=`` of `tune` and
    `batch_cost_and_grad` (it also picks forward sensitivities): an options object
    carrying another adjoint than the default would be silently overridden, so it is
    refused. Constant steps are honoured (the sensitivities then take the same steps).
    """
    if options is None:
        return solver_options("tuning")
    if not isinstance(options, SolverOptions):
        raise ValueError(f"`options` must be a SolverOptions, got {type(options).__name__}.")
    if options.adjoint != diffrax.RecursiveCheckpointAdjoint():
        raise ValueError(
            "The tuning path takes its adjoint from `adjoint=` (tune, batch_cost_and_grad), "
            f"not from `options`; got options with {type(options.adjoint).__name__}: build "
            "them without `adjoint` and pass it as `adjoint=`."
        )
    return options


def with_adjoint(options: SolverOptions, adjoint: diffrax.AbstractAdjoint) -> SolverOptions:
    """`options` differentiated with `adjoint`."""
    return SolverOptions(
        options.solver, options.stepsize_controller, options.dt0, options.max_steps, adjoint
    )


def _number(value):
    return None if value is None else float(value)


def options_identity(options: SolverOptions) -> dict:
    """The options as JSON-safe values, one key each (a checkpoint names the one that
    differs on resume)."""
    controller = options.stepsize_controller
    adaptive = isinstance(controller, diffrax.PIDController)
    return {
        "solver": type(options.solver).__name__,
        "stepsize_controller": type(controller).__name__,
        "rtol": _number(controller.rtol) if adaptive else None,
        "atol": _number(controller.atol) if adaptive else None,
        "dt0": _number(options.dt0),
        "max_steps": int(options.max_steps),
    }


def describe_options(options: SolverOptions) -> str:
    """One line naming the solver, its step control and first step (``tuning.json``)."""
    known = options_identity(options)
    if known["rtol"] is not None:
        control = f"PID rtol={known['rtol']}, atol={known['atol']}"
    elif known["stepsize_controller"] == "ConstantStepSize":
        control = "constant step"
    else:
        control = known["stepsize_controller"]
    return f"{known['solver']}, {control}, dt0={known['dt0']}"
