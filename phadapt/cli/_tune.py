"""``phadapt tune``: gradient tuning of any adaptive law on the paper's case (or any
``--system``), a gradient-free baseline at equal wall time, tuning.json and figures."""

import shutil
import sys
import time

from .._sim import JOB_DEFAULTS
from ._args import (
    add_deployment_arguments,
    add_device_argument,
    add_output_arguments,
    deployment_from,
    positive,
    positive_int,
    run_folder,
    seed,
)
from ._systems import add_system_arguments, case_from

#: ``--law`` names (as ``phadapt compare --controllers`` spells them, and short forms).
LAWS = {"ph_adaptive": "ph_adaptive", "ph": "ph_adaptive", "slotine_li": "slotine_li"}
LAWS["slotine-li"] = "slotine_li"

_TUNING = JOB_DEFAULTS["tuning"]
#: Defaults where the command line leaves them out: the paper's case (and the other
#: built-in models), and robot arms, whose gradient steps cost more and whose cost knows
#: the payload distribution and the torque limits.
DEFAULTS = {
    "model": {"steps": 200, "batch": 64, "heldout": 256, "t1": 20.0, "lr": 0.05},
    "robot": {"steps": 40, "batch": 8, "heldout": 32, "t1": 5.0, "lr": 0.1},
}
#: The solves' ``(rtol, atol)`` where the command line leaves them out: the tuning job's
#: (`JOB_DEFAULTS`), looser for robot arms.
TOLERANCES = {"model": (_TUNING.rtol, _TUNING.atol), "robot": (1e-6, 1e-8)}
#: A robot's payload mass is drawn from this range, relative to the case's payload.
PAYLOAD_RANGE = (0.25, 1.75)
#: A robot's effort weight (effort relative to the torque limits).
ROBOT_CONTROL_WEIGHT = 0.1


def _resolved(args, chosen) -> dict:
    kind = "robot" if chosen.robot is not None else "model"
    if args.fixed_step is not None and (args.rtol, args.atol) != (None, None):
        # A constant step has no error control: tolerances given with it would be ignored.
        raise ValueError(
            "--fixed-step takes no --rtol or --atol (a constant step has no error control)."
        )
    values = {}
    defaults = DEFAULTS[kind] | dict(zip(("rtol", "atol"), TOLERANCES[kind], strict=True))
    for name, default in defaults.items():
        given = getattr(args, name)
        values[name] = default if given is None else given
    values["parameterization"] = args.parameterization or (
        "natural" if kind == "robot" else "log"
    )
    return values


def _options(args, values):
    """The `SolverOptions` of ``--rtol``, ``--atol``, ``--fixed-step``, ``--max-steps``."""
    from .._sim import solver_options

    if args.fixed_step is not None:
        return solver_options("tuning", fixed_step=args.fixed_step, max_steps=args.max_steps)
    return solver_options(
        "tuning", rtol=values["rtol"], atol=values["atol"], max_steps=args.max_steps
    )


def _cost(args, chosen, horizon):
    from .. import TuningCost

    if chosen.robot is None:
        return TuningCost(horizon=horizon)
    from .._batch import PayloadSampler

    payload_mass = _payload_mass(chosen)
    low, high = args.payload_range or tuple(f * payload_mass for f in PAYLOAD_RANGE)
    sampler = PayloadSampler(mass_range=(low, high), com_offset=0.05, q0_spread=0.05)
    limits = None if chosen.torque_limits is None else tuple(chosen.torque_limits)
    return TuningCost(
        horizon=horizon,
        sampler=sampler,
        torque_limits=limits,
        control_weight=ROBOT_CONTROL_WEIGHT if limits is not None else 1e-4,
    )


def _payload_mass(chosen) -> float:
    names = list(chosen.system.parameter_names)
    if "payload.m" not in names:
        raise ValueError(
            f"{chosen.name}: tuning a robot draws its payload; keep the payload uncertain "
            "(--uncertain payload)."
        )
    return float(chosen.system.real[names.index("payload.m")]) or 1.0


def run_tuning(args) -> dict:
    """Tune ``--system`` (default the paper's 2R case) from its default gains and write
    DIR/tuning.json etc."""
    import diffrax
    import jax
    import numpy as np

    from .. import TuningProblem, cma_es_tune, error_envelope, nelder_mead_tune, tune
    from .._batch import CONTROLLERS
    from .._io import write_json
    from .._sim import check_deployment
    from .._tuning import CHECKPOINT_NAME, check_member_memory, sample_members
    from ..plot import plot_tuning_envelopes, plot_tuning_loss, save

    chosen = case_from(args)
    system = chosen.system
    deployment, adaptation = deployment_from(args, system)
    values = _resolved(args, chosen)
    steps, batch, heldout, horizon = (values[n] for n in ("steps", "batch", "heldout", "t1"))
    cost = _cost(args, chosen, horizon)
    save_times = cost.save_times(deployment)
    check_member_memory(system, batch, heldout, num_save=len(save_times))
    check_deployment(deployment, np.asarray(save_times), system)  # before the folder
    options = _options(args, values)
    law = CONTROLLERS[LAWS[args.law]]
    controller = (
        law(system, chosen.trajectory, chosen.gains)
        if adaptation is None
        else law(system, chosen.trajectory, chosen.gains, adaptation)
    )
    adjoint = {
        "auto": None,
        "forward": diffrax.ForwardMode(),
        "reverse": diffrax.RecursiveCheckpointAdjoint(),
    }[args.gradient]
    for name, value in values.items():  # run.json records what ran
        setattr(args, name, value)
    folder = run_folder(args, "tune")
    out = folder.dir
    if folder.resumed_complete:  # extend a complete run: start from its checkpoint
        source = folder.final / CHECKPOINT_NAME
        if not source.exists():
            raise ValueError(f"No checkpoint to resume in {folder.final} (expected {source}).")
        shutil.copyfile(source, out / CHECKPOINT_NAME)
    times, start = [], time.perf_counter()
    key = jax.random.key(args.seed)
    problem = TuningProblem(
        cost=cost,
        train_batch=batch,
        heldout_batch=heldout,
        key=key,
        options=options,
        parameterization=values["parameterization"],
        deployment=deployment,
    )
    result = tune(
        system,
        controller,
        problem=problem,
        steps=steps,
        learning_rate=values["lr"],
        adjoint=adjoint,
        checkpoint_dir=out,
        # An unfinished run killed before its first checkpoint starts from step 0.
        resume=args.resume is not None and (out / CHECKPOINT_NAME).exists(),
        progress=not args.no_progress,
        callback=lambda step, value: times.append(time.perf_counter() - start),
    )
    # tuning.json names the command line's --seed (the key is jax.random.key(seed)).
    report = {("seed" if k == "key" else k): v for k, v in result.to_json().items()}
    report["seed"] = args.seed
    report["run_id"] = folder.run_id
    report["system"], report["law"] = chosen.name, LAWS[args.law]
    report["devices"], report["backend"] = jax.device_count(), jax.default_backend()
    x_heldout = sample_members(system, controller, cost, heldout, jax.random.split(key)[1])
    baseline_history = []
    if args.baseline != "none":
        search = nelder_mead_tune if args.baseline == "nelder-mead" else cma_es_tune
        # Equal wall time: the gradient's, compile included.
        budget = max(result.wall_time_s, 1e-3)
        baseline = search(
            system,
            controller,
            problem=problem,
            max_evals=10**6,  # the wall time is the budget
            max_seconds=budget,
        )
        baseline_history = baseline.evaluations
        base_failed = baseline.heldout["failed_final"]
        report["baseline"] = {
            "method": {
                "nelder-mead": "Nelder-Mead (scipy, adaptive)",
                "cma-es": "CMA-ES (pycma)",
            }[args.baseline]
            + f" over the same parameters ({values['parameterization']}), same training "
            "batch, the gradient's wall time",
            "evaluations": len(baseline_history),
            "simulations": len(baseline_history) * batch,
            "wall_time_s": baseline_history[-1][1] if baseline_history else 0.0,
            "train_best": baseline_history[-1][2] if baseline_history else None,
            "heldout_final": baseline.heldout["final"],
            "heldout_failed": base_failed,
            "final_gains": baseline.params.to_gains().diagonals(),
        }
    report["gradient"] = {
        "method": f"Adam on {values['parameterization']} parameters, "
        f"{result.optimizer['gradient']}-mode gradient through the solve",
        "simulations": steps * batch,
        "wall_time_s": result.wall_time_s,
        "train_best": float(np.min(result.loss_history)) if result.loss_history else None,
    }
    write_json(out / "tuning.json", report)
    if result.loss_history:
        grad_times = (
            np.asarray(times)
            if len(times) == len(result.loss_history)
            else (np.linspace(0, result.wall_time_s, len(result.loss_history)))
        )
        loss = np.asarray(result.loss_history)
        save(plot_tuning_loss(loss, grad_times, baseline_history, batch), out / "loss.png")
    before = error_envelope(system, controller, controller.gains, x_heldout, horizon)
    after = error_envelope(system, controller, result.params.to_gains(), x_heldout, horizon)
    save(plot_tuning_envelopes(before, after), out / "envelope.png")
    folder.commit()
    return report


def add_parser(sub) -> None:
    p = sub.add_parser(
        "tune", help="tune Kp, Kd, Ka of an adaptive law by gradient descent through the solve"
    )
    add_system_arguments(p)
    p.add_argument(
        "--law",
        choices=tuple(LAWS),
        default="ph_adaptive",
        help="the adaptive law to tune (default the paper's PH law)",
    )
    model, robot = DEFAULTS["model"], DEFAULTS["robot"]

    def default(name):
        return f"(default {model[name]}; robots {robot[name]})"

    p.add_argument("--steps", type=positive_int, help=f"optimizer steps {default('steps')}")
    p.add_argument("--batch", type=positive_int, help=f"training batch {default('batch')}")
    p.add_argument("--heldout", type=positive_int, help=f"held-out batch {default('heldout')}")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--lr", type=positive, help=f"Adam learning rate {default('lr')}")
    p.add_argument("--t1", type=positive, metavar="SECONDS", help=f"horizon T {default('t1')}")
    p.add_argument(
        "--parameterization",
        choices=("log", "cholesky", "natural"),
        help="what is tuned: log-diagonals (default), full matrices, or per-joint natural "
        "frequency and damping ratio plus an adaptation gain per kind (default for robots)",
    )
    p.add_argument(
        "--gradient",
        choices=("auto", "forward", "reverse"),
        default="auto",
        help="forward or reverse mode through the solve (auto: forward for robots)",
    )
    p.add_argument(
        "--payload-range",
        type=positive,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="robots: the payload mass range of the members (kg; default "
        f"{PAYLOAD_RANGE[0]}-{PAYLOAD_RANGE[1]} x the case's payload)",
    )
    for index, name in enumerate(("rtol", "atol")):
        p.add_argument(
            f"--{name}",
            type=positive,
            help=f"{name} of each solve (default {TOLERANCES['model'][index]}; robots "
            f"{TOLERANCES['robot'][index]})",
        )
    p.add_argument(
        "--fixed-step",
        type=positive,
        metavar="H",
        help="constant step H instead of PID control",
    )
    p.add_argument(
        "--max-steps",
        type=positive_int,
        default=_TUNING.max_steps,
        help="step budget of each solve (raise it for long horizons)",
    )
    p.add_argument(
        "--baseline",
        choices=("nelder-mead", "cma-es", "none"),
        default="nelder-mead",
        help="gradient-free search at the gradient's wall time (cma-es needs phadapt[bench])",
    )
    p.add_argument("--no-baseline", dest="baseline", action="store_const", const="none")
    add_output_arguments(p, resume=True)
    p.add_argument("--no-progress", action="store_true")
    add_device_argument(p)
    add_deployment_arguments(p)
    p.set_defaults(handler=_run)


def _run(args) -> int:
    import numpy as np

    start = time.perf_counter()
    report = run_tuning(args)
    held = report["heldout"]
    j0, j1 = held["initial"], held["final"]
    count = report["cost"]["heldout_batch"]

    def fmt(j, failed):
        return f"{j:.5g}" if j is not None else f"failed ({failed} of {count} members)"

    change = "" if None in (j0, j1) else f" ({100 * (1 - j1 / j0):.1f} % lower)"
    print(
        f"held-out J: {fmt(j0, held['failed_initial'])} -> {fmt(j1, held['failed_final'])}{change}"
    )
    parts0, parts1 = held.get("parts_initial"), held.get("parts_final")
    if parts0 and parts1:
        line = f"  tracking (1/T) int |qbar|^2: {parts0['tracking']:.4g} -> {parts1['tracking']:.4g}"
        if parts1["peak_torque_ratio"] is not None:
            line += (
                f"; peak |u|/limit {parts0['peak_torque_ratio']:.2f} -> "
                f"{parts1['peak_torque_ratio']:.2f}; saturation "
                f"{100 * parts0['saturation']:.2f} % -> {100 * parts1['saturation']:.2f} %"
            )
        print(line)
    for name in ("kp", "kd", "ka"):
        print(
            f"  {name}: {np.round(report['initial_gains'][name], 3).tolist()} -> "
            f"{np.round(report['final_gains'][name], 3).tolist()}"
        )
    if report.get("stopped"):
        print(f"phadapt: warning: tuning {report['stopped']}", file=sys.stderr)
    if "baseline" in report:
        b = report["baseline"]
        print(
            f"{b['method'].split(' (')[0]}, {b['evaluations']} evaluations: held-out J "
            f"{fmt(b['heldout_final'], b['heldout_failed'])}"
            f" in {b['wall_time_s']:.1f} s (Adam: {report['gradient']['wall_time_s']:.1f} s)"
        )
    print(
        f"wrote {args.out}/tuning.json loss.png envelope.png "
        f"in {time.perf_counter() - start:.1f} s"
    )
    if j1 is None:
        print(
            f"phadapt: error: the tuned gains fail on {held['failed_final']} of "
            f"{count} held-out members: the result is not usable (lower --lr or "
            "raise --max-steps)",
            file=sys.stderr,
        )
        return 1
    return 0
