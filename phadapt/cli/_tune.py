"""``phadapt tune``: gradient tuning of the paper's case (or any ``--system``), the
gradient-free baseline, tuning.json and figures."""

import shutil
import sys
import time

from .._sim import JOB_DEFAULTS
from ._args import (
    add_device_argument,
    add_output_arguments,
    positive,
    positive_int,
    run_folder,
    seed,
)
from ._systems import add_system_arguments, case_from


def run_tuning(args) -> dict:
    """Tune ``--system`` (default the paper's 2R case) from its default gains and write
    DIR/tuning.json etc."""
    import jax
    import numpy as np

    from .. import (
        AdaptivePH,
        PositiveGains,
        TuningCost,
        batch_cost,
        error_envelope,
        nelder_mead_tune,
        sample_initial_states,
        tune,
    )
    from .._io import write_json
    from .._tuning import CHECKPOINT_NAME
    from ..plot import plot_tuning_envelopes, plot_tuning_loss, save

    steps, batch, heldout, seed = args.steps, args.batch, args.heldout, args.seed
    horizon, resume, baseline = args.t1, args.resume, not args.no_baseline
    cost = TuningCost(horizon=horizon, max_steps=args.max_steps)
    folder = run_folder(args, "tune")
    out = folder.dir
    if folder.resumed_complete:  # extend a complete run: start from its checkpoint
        source = folder.final / CHECKPOINT_NAME
        if not source.exists():
            raise ValueError(f"No checkpoint to resume in {folder.final} (expected {source}).")
        shutil.copyfile(source, out / CHECKPOINT_NAME)
    chosen = case_from(args)
    system, trajectory = chosen.system, chosen.trajectory
    controller = AdaptivePH(system, trajectory, chosen.gains)
    times, start = [], time.perf_counter()
    checkpoint_dir = out
    result = tune(
        system,
        controller,
        steps=steps,
        train_batch=batch,
        heldout_batch=heldout,
        seed=seed,
        cost=cost,
        learning_rate=args.lr,
        checkpoint_dir=checkpoint_dir,
        # An unfinished run killed before its first checkpoint starts from step 0.
        resume=resume is not None and (out / CHECKPOINT_NAME).exists(),
        progress=not args.no_progress,
        callback=lambda step, value: times.append(time.perf_counter() - start),
    )
    report = result.to_json()
    report["run_id"] = folder.run_id
    report["devices"], report["backend"] = jax.device_count(), jax.default_backend()
    key_train, key_heldout = jax.random.split(jax.random.PRNGKey(seed))
    x_heldout = sample_initial_states(system, controller, cost, heldout, key_heldout)
    nm_history = []
    if baseline:
        x_train = sample_initial_states(system, controller, cost, batch, key_train)
        params0 = PositiveGains.from_gains(controller.gains)
        nm_params, nm_history = nelder_mead_tune(
            params0, system, controller, x_train, cost, max_evals=max(steps, 1)
        )
        nm_heldout, nm_status = batch_cost(nm_params, system, controller, x_heldout, cost)
        nm_failed = int(np.sum(np.asarray(nm_status) != 0))
        report["baseline"] = {
            "method": "Nelder-Mead (scipy, adaptive) in log-gain space, same training batch",
            "evaluations": len(nm_history),
            "simulations": len(nm_history) * batch,
            "wall_time_s": nm_history[-1][1] if nm_history else 0.0,
            "train_best": nm_history[-1][2] if nm_history else None,
            "heldout_final": float(nm_heldout) if nm_failed == 0 else None,
            "heldout_failed": nm_failed,
            "final_gains": nm_params.to_gains().diagonals(),
        }
    report["gradient"] = {
        "method": "Adam on log-gains, gradient by RecursiveCheckpointAdjoint",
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
        save(plot_tuning_loss(loss, grad_times, nm_history, batch), out / "loss.png")
    before = error_envelope(system, controller, controller.gains, x_heldout, horizon)
    after = error_envelope(system, controller, result.params.to_gains(), x_heldout, horizon)
    save(plot_tuning_envelopes(before, after), out / "envelope.png")
    folder.commit()
    return report


def add_parser(sub) -> None:
    p = sub.add_parser("tune", help="tune Kp, Kd, Ka by gradient descent through the solve")
    add_system_arguments(p)
    p.add_argument("--steps", type=positive_int, default=200, help="optimizer steps")
    p.add_argument("--batch", type=positive_int, default=64, help="training batch size")
    p.add_argument("--heldout", type=positive_int, default=256, help="held-out batch size")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--lr", type=positive, default=0.05, help="Adam learning rate")
    p.add_argument("--t1", type=positive, default=20.0, metavar="SECONDS", help="horizon T")
    p.add_argument(
        "--max-steps",
        type=positive_int,
        default=JOB_DEFAULTS["tuning"].max_steps,
        help="step budget of each solve (raise it for long horizons)",
    )
    add_output_arguments(p, resume=True)
    p.add_argument("--no-baseline", action="store_true", help="skip Nelder-Mead")
    p.add_argument("--no-progress", action="store_true")
    add_device_argument(p)
    p.set_defaults(handler=_run)


def _run(args) -> int:
    import numpy as np

    start = time.perf_counter()
    report = run_tuning(args)
    held = report["heldout"]
    j0, j1 = held["initial"], held["final"]

    def fmt(j, failed):
        return f"{j:.5g}" if j is not None else f"failed ({failed} of {args.heldout} members)"

    change = "" if None in (j0, j1) else f" ({100 * (1 - j1 / j0):.1f} % lower)"
    print(
        f"held-out J: {fmt(j0, held['failed_initial'])} -> {fmt(j1, held['failed_final'])}{change}"
    )
    for name in ("kp", "kd", "ka"):
        print(
            f"  {name}: {np.round(report['initial_gains'][name], 3).tolist()} -> "
            f"{np.round(report['final_gains'][name], 3).tolist()}"
        )
    if "baseline" in report:
        b = report["baseline"]
        print(
            f"Nelder-Mead, {b['simulations']} simulations: held-out J "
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
            f"{args.heldout} held-out members: the result is not usable (lower --lr or "
            "raise --max-steps)",
            file=sys.stderr,
        )
        return 1
    return 0
