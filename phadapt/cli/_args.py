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


def seed(text: str) -> int:
    """A seed jax accepts: an integer in [-2**63, 2**63)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text}") from None
    if not -(2**63) <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must lie in [-2**63, 2**63), got {text}")
    return value


def add_output_arguments(parser, resume: bool = False) -> None:
    """``--out`` (required unless ``--resume``), ``--overwrite`` and, with `resume`,
    ``--resume DIR`` (continue the unfinished run of DIR)."""
    parser.add_argument(
        "--out",
        required=not resume,
        help="output folder (written as one unit: OUT.partial, renamed onto OUT when done)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a complete run in --out (or discard an unfinished one)",
    )
    if resume:
        parser.add_argument(
            "--resume",
            metavar="DIR",
            help="continue the interrupted run of DIR (or extend its complete run); "
            "give the same arguments as that run",
        )


def run_folder(args, command: str):
    """The `RunFolder` of the arguments `add_output_arguments` added, checked before
    anything is computed."""
    import pathlib

    from .._io import RunFolder

    resume = getattr(args, "resume", None)
    out = args.out if args.out is not None else resume

    def folder_of(path):
        path = pathlib.Path(path).absolute()
        return path.with_name(path.name.removesuffix(".partial"))

    if resume is not None and args.out is not None and folder_of(args.out) != folder_of(resume):
        raise ValueError(
            "--resume continues the run in its own folder: give --out the same folder as "
            "--resume, or leave --out out."
        )
    folder = RunFolder(out, command, overwrite=args.overwrite, resume=resume is not None)
    args.out = str(folder.final)
    return folder
