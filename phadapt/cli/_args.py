"""Argument types shared by the subcommands: each refuses a bad value with one line."""

import argparse

from .._sim import JOB_DEFAULTS


def positive(text: str) -> float:
    value = float(text)
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text}")
    return value


def finite(text: str) -> float:
    value = float(text)
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def non_negative(text: str) -> float:
    value = float(text)
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {text}")
    return value


def relative_spread(text: str) -> float:
    value = non_negative(text)
    if value >= 1:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1) (relative), got {text}")
    return value


def add_solver_arguments(parser, job: str = "batch") -> None:
    """``--rtol``, ``--atol``, ``--fixed-step``, ``--max-steps``, defaulting to the job's
    `JOB_DEFAULTS` (read back by `solver_options_from`)."""
    defaults = JOB_DEFAULTS[job]
    parser.set_defaults(solver_job=job)
    parser.add_argument("--rtol", type=positive, default=defaults.rtol)
    parser.add_argument("--atol", type=positive, default=defaults.atol)
    parser.add_argument(
        "--fixed-step",
        type=positive,
        metavar="H",
        help="constant step H instead of PID control",
    )
    parser.add_argument("--max-steps", type=positive_int, default=defaults.max_steps)


def solver_options_from(args):
    """The `SolverOptions` of the arguments `add_solver_arguments` added."""
    from .._sim import solver_options

    return solver_options(
        args.solver_job,
        rtol=args.rtol,
        atol=args.atol,
        fixed_step=args.fixed_step,
        max_steps=args.max_steps,
    )


def add_device_argument(parser) -> None:
    """``--devices N``: XLA host devices to split batches over (default: one per core)."""
    parser.add_argument(
        "--devices",
        type=positive_int,
        default=None,
        metavar="N",
        help="host devices to split each batch over (default: one per CPU core)",
    )
