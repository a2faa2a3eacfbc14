"""``phadapt montecarlo``: a batch over initial errors and real parameters (the paper's 2R
case by default, any ``--system``)."""

import threading

from ._args import (
    add_batch_arguments,
    add_draw_arguments,
    add_output_arguments,
    deployment_from,
    non_negative,
    run_folder,
    solver_options_from,
)
from ._systems import add_system_arguments, case_from


def add_parser(sub) -> None:
    mc = sub.add_parser(
        "montecarlo",
        help="Monte Carlo over initial errors and real parameters (results.npz, figures)",
        description="Closed loops of the paper's 2R arm over random initial errors and real "
        "parameters; writes results.npz, summary.json and figures into --out.",
    )
    add_output_arguments(mc, resume=True)
    add_system_arguments(mc)
    add_draw_arguments(mc, members=4096)
    vel = mc.add_mutually_exclusive_group()
    vel.add_argument(
        "--p0-spread",
        type=non_negative,
        default=None,
        metavar="P",
        help="p(0)_i uniform in [-P, P] (default 0: the paper's p(0) = 0)",
    )
    vel.add_argument(
        "--ybar0-spread",
        type=non_negative,
        default=None,
        metavar="V",
        help="instead: ybar(0)_i uniform in [-V, V], p(0) = M(q0) (qd'(0) + ybar(0))",
    )
    mc.add_argument(
        "--param-center",
        choices=("real", "nominal"),
        default="real",
        help="centre of the parameter spread (default: Table I real values)",
    )
    add_batch_arguments(mc, chunk=1024)
    mc.add_argument(
        "--nominal",
        action="store_true",
        help="run the nominal law (30) instead of the adaptive law (33)-(34)",
    )
    mc.add_argument(
        "--compare-n",
        type=int,
        default=1024,
        metavar="M",
        help="also run the other law on the first M members for the envelope "
        "figure (0: skip; default 1024)",
    )
    mc.add_argument(
        "--trajectories",
        type=int,
        default=0,
        metavar="K",
        help="keep full trajectories of the first K members (trajectories.npz)",
    )
    sweep_help = "also run the Sec. V sweep of ||qbar(0)|| (sweep.png, sweep.json)"
    mc.add_argument("--sweep", action="store_true", help=sweep_help)
    batching_help = (
        "per-member: each member its own adaptive solve (default); shared-step: one "
        "batch-last solve per device, faster on CPU, members share the step count"
    )
    batching = ("per-member", "shared-step")
    mc.add_argument("--batching", choices=batching, default="per-member", help=batching_help)
    mc.add_argument("--no-progress", action="store_true")
    mc.set_defaults(handler=run)


def _setup(args):
    from .. import AdaptivePH, NominalTracking, UniformSampler

    chosen = case_from(args)
    system, trajectory, gains = chosen.system, chosen.trajectory, chosen.gains
    deployment, adaptation = deployment_from(args, system)
    laws = {
        "adaptive": AdaptivePH(system, trajectory, gains, adaptation),
        "nominal": NominalTracking(system, trajectory, gains),
    }
    ybar = args.ybar0_spread is not None
    sampler = UniformSampler(
        args.q0_spread,
        args.param_spread,
        (args.ybar0_spread if ybar else args.p0_spread) or 0.0,
        velocity="ybar" if ybar else "p",
        center=args.param_center,
    )
    return system, laws, sampler, solver_options_from(args), deployment


def run(args) -> int:
    import shutil
    import sys

    import jax

    from .. import monte_carlo, summarize
    from .._config import command_precision
    from .._io import write_json
    from .._sim import check_sample_memory
    from ..plot import plot_envelope, plot_final_estimates, plot_settling_histogram, save

    if args.compare_n < 0 or args.trajectories < 0:
        raise ValueError("--compare-n and --trajectories must be >= 0.")
    if args.num_save < 2:  # refused before OUT.partial is made, as compare does
        raise ValueError(f"--num-save must be at least 2, got {args.num_save}.")
    precision = command_precision()
    system, laws, sampler, options, deployment = _setup(args)
    main_law = "nominal" if args.nominal else "adaptive"
    other_law = "adaptive" if args.nominal else "nominal"
    common = dict(
        key=jax.random.key(args.seed),
        sampler=sampler,
        t1=args.t1,
        num_save=args.num_save,
        settle_tol=args.settle_tol,
        options=options,
        chunk=args.chunk,
        progress=not args.no_progress,
        batching=args.batching,
        deployment=deployment,
    )
    n_other = min(args.compare_n, args.n)
    check_size(system, args.n, args.num_save)
    check_sample_memory(deployment, args.t1, args.num_save, system.dof, min(args.chunk, args.n))
    folder = run_folder(args, "montecarlo")  # a complete run is not resumed: refused
    out = folder.dir
    comparison = None
    main_traced = threading.Event()
    if n_other:
        print(
            f"also solving the {other_law} law on the first {n_other} members for the "
            "envelope figure, alongside (--compare-n 0 skips it)"
        )
        comparison = _Alongside(
            main_traced,
            monte_carlo,
            system,
            laws[other_law],
            n_other,
            checkpoint_dir=out / "chunks" / other_law,
            **(common | dict(progress=False)),
        )
    try:
        result = monte_carlo(
            system,
            laws[main_law],
            args.n,
            trajectories=range(min(args.trajectories, args.n)),
            checkpoint_dir=out / "chunks" / main_law,
            traced=main_traced,
            **common,
        )
        result.save(out)
        other = None if comparison is None else comparison.result()
    except BaseException:
        if comparison is not None:
            comparison.stop()  # nothing may write into the folder once this one ends
        raise
    summary = summarize(result)
    envelopes = {f"{main_law}": result}
    if other is not None:
        envelopes[f"{other_law} (first {other.n} members)"] = other
        summary["comparison"] = {
            k: v for k, v in summarize(other).items() if k != "failed_members"
        }
        summary["comparison"]["controller_law"] = other_law
    summary["controller_law"] = main_law
    summary["precision"] = precision
    summary["run_id"] = folder.run_id
    write_json(out / "summary.json", summary)
    save(plot_envelope(envelopes), out / "envelope.png")
    save(plot_settling_histogram(result), out / "settling_time.png")
    save(plot_final_estimates(result, system.nominal), out / "estimates.png")
    if result.trajectories is not None:
        _save_trajectories(result, out / "trajectories.npz")
    if args.sweep:
        _sweep(system, laws["adaptive"], args, out, deployment)
    shutil.rmtree(out / "chunks")
    final = folder.commit()
    _report(summary, final)
    if summary["n_failed"] == summary["n"]:
        print(
            f"phadapt: error: all {summary['n']} members failed "
            f"({summary['failures_by_status']}); no statistic is usable (results in {final})",
            file=sys.stderr,
        )
        return 1
    return 0


class _Alongside:
    """``fn(*args, stop=event, **kwargs)`` in a thread that starts once `after` is set;
    `result` waits for it and re-raises what it raised, `stop` sets the event (`fn`
    stops between two chunks) and waits. The comparison runs alongside the main Monte Carlo: it starts once the
    main one has traced and lowered its chunk (two traces at once share the GIL and both
    finish late), then its trace and compile overlap the main one's compile, and its
    chunks interleave with the main run's on the devices. Its checkpoints are its own
    (written atomically), and it has stopped before the command ends, however it ends."""

    def __init__(self, after: threading.Event, fn, *args, **kwargs):
        from .._batch._engine import Stopped

        self._outcome = {}
        self._stop = threading.Event()
        self._after = after

        def run():
            try:
                after.wait()
                if self._stop.is_set():
                    raise Stopped("stopped before it started")
                self._outcome["value"] = fn(*args, stop=self._stop, **kwargs)
            except BaseException as error:  # re-raised in the caller's thread
                self._outcome["error"] = error

        self._thread = threading.Thread(target=run, name="phadapt-comparison", daemon=True)
        self._thread.start()

    def result(self):
        self._thread.join()
        if "error" in self._outcome:
            raise self._outcome["error"]
        return self._outcome["value"]

    def stop(self) -> None:
        self._stop.set()
        self._after.set()  # a thread still waiting to start wakes, sees the stop, returns
        self._thread.join()


def check_size(system, n: int, num_save: int) -> None:
    from .._batch import check_memory

    check_memory(system, n, num_save)


def _save_trajectories(result, path) -> None:
    import numpy as np

    from .._io import write_atomic

    sols = result.trajectories
    fields = ("q", "p", "zhat", "qbar", "ybar", "u", "estimates", "lyapunov")
    arrays = {f: np.asarray(getattr(sols, f)) for f in fields}
    arrays |= dict(index=result.trajectory_indices, ts=np.asarray(sols.ts[0]))
    write_atomic(path, lambda f: np.savez(f, **arrays))


def _sweep(system, controller, args, out, deployment) -> None:
    from .._io import write_json
    from ..paper import initial_error_sweep, sec5_finding
    from ..plot import plot_sweep, save

    # The sweep runs the loop the main run ran: same solver, deployment and batching.
    kwargs = dict(
        t1=args.t1,
        num_save=args.num_save,
        settle_tol=args.settle_tol,
        options=solver_options_from(args),
        deployment=deployment,
        batching=args.batching,
        chunk=args.chunk,
        progress=not args.no_progress,
    )
    sweeps = {
        "p(0) = 0 (paper)": initial_error_sweep(system, controller, velocity="p", **kwargs),
        "ybar(0) = 0": initial_error_sweep(system, controller, velocity="ybar", **kwargs),
    }
    findings = [sec5_finding(s) for s in sweeps.values()]
    write_json(out / "sweep.json", findings)
    save(plot_sweep(sweeps), out / "sweep.png")
    for f in findings:
        print(
            f"Sec. V sweep ({f['velocity']}): {f['verdict']}; median settling time "
            f"{f['settling_time_median']} s at ||qbar(0)|| = {f['radii']}"
        )


def _report(summary: dict, out) -> None:
    pct = summary["percentiles"]

    def med(name):
        value = pct.get(name, {}).get("p50")
        return "n/a" if value is None else f"{value:.4g}"

    print(
        f"{summary['controller_law']}: n={summary['n']} failed={summary['n_failed']} "
        f"not settled={summary['n_not_settled']} "
        + (
            f"L2-bound violations={summary['l2_bound_violations']}\n"
            if summary["certificate_holds"] and summary.get("precision") != "float32"
            else "no certificate (balance (38) and bound (45) do not apply here)\n"
            if not summary["certificate_holds"]
            else "no certificate (float32: the bound (45) is not checked at that precision)\n"
        )
        + f"  max saturation fraction (median)={med('saturation_fraction_max')} "
        f"estimate-error bound (median)={med('estimate_error_max')}\n"
        f"  median ise={med('ise')} settling={med('settling_time')} s "
        f"final |qbar|={med('qbar_final_norm')} param err={med('parameter_error_final_norm')}\n"
        f"  wall {summary['wall_time_s']:.1f} s, "
        f"{summary['trajectories_per_second']:.1f} trajectories/s on "
        f"{summary['devices']} {summary['backend']} device(s)\n"
        f"wrote {out}/results.npz summary.json envelope.png settling_time.png estimates.png"
    )
