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

    defaults = JOB_DEFAULTS[args.solver_job]
    if args.fixed_step is not None and (args.rtol, args.atol) != (defaults.rtol, defaults.atol):
        # A constant step has no error control: tolerances given with it would be ignored.
        raise ValueError(
            "--fixed-step takes no --rtol or --atol (a constant step has no error control)."
        )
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
    folder = RunFolder(
        out,
        command,
        overwrite=args.overwrite,
        resume=resume is not None,
        arguments=recorded_arguments(args),
        extend=_extends(command),
    )
    args.out = str(folder.final)
    args._run_folder = folder  # `main` discards it on a refusal, names it on Ctrl-C
    return folder


def _extends(command: str) -> tuple[str, ...] | None:
    """What a complete run of `command` needs for ``--resume`` to extend it (None: it
    cannot be): a tuning run goes on from its checkpoint."""
    if command != "tune":
        return None
    from .._tuning import CHECKPOINT_NAME

    return (CHECKPOINT_NAME,)


def recorded_arguments(args) -> dict:
    """Every parsed argument, defaults included (what the run's numbers came from, for
    ``run.json``): JSON values as they are (`write_json` makes non-finite floats null),
    anything else as its text."""
    import json

    recorded = {}
    for name, value in sorted(vars(args).items()):
        if callable(value) or name.startswith("_"):  # the handler, the run folder
            continue
        try:
            json.dumps(value)
        except TypeError:
            value = str(value)
        recorded[name] = value
    return recorded


# -- deployment: sampled-data control, sensors, actuators, robust adaptation ------------


def _kind_and_numbers(
    text: str, kinds: dict[str, int], signed: tuple[str, ...] = ()
) -> tuple[str, list[float]]:
    """``KIND[:X[:Y]]`` with the number of values each kind takes, all >= 0 except the
    first of the `signed` kinds."""
    kind, *rest = text.split(":")
    if kind not in kinds or len(rest) != kinds[kind]:
        forms = ", ".join(k + ":X" * n for k, n in kinds.items())
        raise argparse.ArgumentTypeError(f"must be one of {forms}, got {text}")
    try:
        numbers = [float(x) for x in rest]
    except ValueError:
        raise argparse.ArgumentTypeError(f"values must be numbers, got {text}") from None
    if any(not abs(x) < float("inf") for x in numbers):
        raise argparse.ArgumentTypeError(f"values must be finite, got {text}")
    if any(x < 0 for x in numbers[1 if kind in signed else 0 :]):
        which = "values after the first" if kind in signed else "values"
        raise argparse.ArgumentTypeError(f"{which} must be >= 0, got {text}")
    return kind, numbers


def velocity_spec(text: str):
    """``exact``, ``difference`` or ``filtered:TAU`` (TAU > 0 seconds)."""
    kind, numbers = _kind_and_numbers(text, {"exact": 0, "difference": 0, "filtered": 1})
    if kind == "filtered" and not numbers[0] > 0:
        raise argparse.ArgumentTypeError(f"filtered:TAU needs TAU > 0, got {text}")
    return kind, (numbers[0] if numbers else 0.0)


def disturbance_spec(text: str):
    """``constant:A``, ``sine:A:HZ`` or ``noise:STD:HZ`` (HZ > 0 for noise; A of either
    sign, as `Disturbance` takes it)."""
    kinds = {"constant": 1, "sine": 2, "noise": 2}
    kind, numbers = _kind_and_numbers(text, kinds, signed=("constant", "sine"))
    if kind == "noise" and not numbers[1] > 0:
        raise argparse.ArgumentTypeError(f"noise:STD:HZ needs HZ > 0, got {text}")
    return kind, numbers


def adaptation_spec(text: str):
    """``plain``, ``projection`` (masses in [0.1, 10] x nominal, friction >= 0),
    ``sigma:S`` or ``deadzone:D``."""
    kinds = {"plain": 0, "projection": 0, "sigma": 1, "deadzone": 1}
    return _kind_and_numbers(text, kinds)


def add_deployment_arguments(parser) -> None:
    """The deployment options (read back by `deployment_from`): sampled-data control,
    sensors, actuators, robust adaptation, trajectory initialization."""
    group = parser.add_argument_group("before the robot (default: the paper's ideal loop)")
    group.add_argument("--sample-rate", type=positive, metavar="HZ", help="ZOH controller")
    group.add_argument("--delay-samples", type=int, default=0, metavar="K")
    group.add_argument("--q-noise", type=non_negative, default=0.0, metavar="STD")
    group.add_argument("--encoder-counts", type=positive_int, metavar="N")
    group.add_argument(
        "--velocity",
        type=velocity_spec,
        default=("exact", 0.0),
        metavar="exact|difference|filtered:TAU",
    )
    group.add_argument("--torque-limit", type=positive, nargs="+", metavar="A")
    group.add_argument(
        "--disturbance", type=disturbance_spec, metavar="constant:A|sine:A:HZ|noise:STD:HZ"
    )
    group.add_argument(
        "--adaptation",
        type=adaptation_spec,
        default=("plain", []),
        metavar="plain|projection|sigma:S|deadzone:D",
    )
    group.add_argument("--init-trajectory", type=positive, metavar="SECONDS")


def add_draw_arguments(parser, *, members: int) -> None:
    """``--n`` (default `members`), ``--seed``, ``--q0-spread`` and ``--param-spread``:
    the members a batch command (``montecarlo``, ``compare``) draws."""
    parser.add_argument(
        "--n", type=positive_int, default=members, help=f"members (default {members})"
    )
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument(
        "--q0-spread",
        type=non_negative,
        default=0.5,
        metavar="RAD",
        help="qbar(0)_i uniform in [-RAD, RAD] (default 0.5)",
    )
    parser.add_argument(
        "--param-spread",
        type=relative_spread,
        default=0.2,
        metavar="REL",
        help="real parameters uniform within +-REL relative (default 0.2)",
    )


def add_batch_arguments(parser, *, chunk: int) -> None:
    """``--t1``, ``--num-save``, ``--settle-tol``, ``--chunk`` (default `chunk`), the batch
    solver's options (`add_solver_arguments`), ``--devices`` and the deployment's
    (`add_deployment_arguments`): how a batch command solves its members."""
    parser.add_argument("--t1", type=positive, default=40.0, metavar="SECONDS")
    parser.add_argument(
        "--num-save",
        type=positive_int,
        default=401,
        help="grid for max/settling/envelope (default 401)",
    )
    parser.add_argument("--settle-tol", type=positive, default=0.01, metavar="RAD")
    parser.add_argument(
        "--chunk", type=positive_int, default=chunk, help="members per compiled call"
    )
    add_solver_arguments(parser, "batch")
    add_device_argument(parser)
    add_deployment_arguments(parser)


def deployment_from(args, system):
    """``(Deployment or None, adaptation or None)`` from `add_deployment_arguments`'s
    options; **raises** `ValueError` (`main` prints it as one line) for inconsistent ones."""
    from .._controllers import DeadZone, Projection, SigmaModification
    from .._sim import Actuator, Deployment, Disturbance, Sensor

    def refuse(message):
        raise ValueError(message)

    kind, numbers = args.adaptation
    adaptation = {
        "plain": lambda: None,
        "projection": lambda: Projection.relative(system.nominal),
        "sigma": lambda: SigmaModification(numbers[0]),
        "deadzone": lambda: DeadZone(numbers[0]),
    }[kind]()
    limit = args.torque_limit
    if limit is not None and len(limit) not in (1, system.dof):
        refuse(f"--torque-limit takes 1 or {system.dof} values, got {len(limit)}")
    if args.delay_samples < 0:
        refuse(f"--delay-samples must be >= 0, got {args.delay_samples}")
    dist = None
    if args.disturbance is not None:
        dkind, values = args.disturbance
        dist = Disturbance(dkind, values[0], values[1] if len(values) > 1 else 0.0)
    velocity, tau = args.velocity
    sensor = Sensor(args.q_noise, args.encoder_counts, velocity, tau)
    actuator = Actuator(None if limit is None else jnp_array(limit), dist)
    hardware = not (sensor.ideal and actuator.ideal and args.delay_samples == 0)
    if args.sample_rate is None and hardware:
        refuse("sensors, actuators and delays need --sample-rate HZ")
    ignored = _solver_options_given(args)
    if args.sample_rate is not None and ignored:
        refuse(
            f"--sample-rate takes no {' or '.join(ignored)}: a sampled loop integrates the "
            "plant by fixed RK4 substeps per sample, not by the solver"
        )
    horizon = getattr(args, "t1", None)
    if args.sample_rate is not None and horizon is not None:
        if args.delay_samples >= horizon * args.sample_rate:
            refuse(
                f"--delay-samples {args.delay_samples} is not shorter than the horizon "
                f"(--t1 {horizon:g} s = {horizon * args.sample_rate:g} samples at "
                f"{args.sample_rate:g} Hz): no torque would ever be applied"
            )
    if (
        getattr(args, "nominal", False)
        and kind != "plain"
        and not getattr(args, "compare_n", 0)
    ):
        refuse(
            f"--adaptation {kind} changes the adaptive law only: with --nominal it applies "
            "to the comparison alone, and --compare-n 0 runs none"
        )
    if args.sample_rate is None and args.init_trajectory is None:
        return None, adaptation
    deployment = Deployment(
        args.sample_rate,
        args.delay_samples,
        sensor,
        actuator,
        blend_time=args.init_trajectory,
    )
    return deployment, adaptation


def _solver_options_given(args) -> list[str]:
    """The solver options (``--fixed-step``, ``--rtol``, ``--atol``) given other than
    their defaults (a command without `add_solver_arguments`'s job defaults them to None)."""
    job = getattr(args, "solver_job", None)
    given = [] if getattr(args, "fixed_step", None) is None else ["--fixed-step"]
    for name in ("rtol", "atol"):
        value = getattr(args, name, None)
        if value is not None and value != (getattr(JOB_DEFAULTS[job], name) if job else None):
            given.append(f"--{name}")
    return given


def jnp_array(values):
    import jax.numpy as jnp

    return jnp.asarray(values, float)
