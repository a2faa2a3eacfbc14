"""``phadapt tune``: gradient tuning, the gradient-free baseline, JSON and figures."""

import json
import pathlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._controller import AdaptivePH
from ._models import paper_gains, paper_trajectory, planar_2r
from ._plotting import plt, save
from ._tuning import TuningCost, batch_cost, sample_initial_states, solve_for_cost, tune


def error_envelope(system, controller, gains, x0s, horizon, num=201):
    """Median and 5-95 % band of ``||qbar(t)||`` over the initial states ``x0s``."""
    controller = eqx.tree_at(lambda c: c.gains, controller, gains)
    cost = TuningCost(horizon=horizon)
    ts = jnp.linspace(0.0, horizon, num)

    @jax.jit
    def norms(x0s):
        def one(x0):
            return jnp.linalg.norm(
                solve_for_cost(system, controller, x0, ts, cost).qbar, axis=1
            )

        return jax.vmap(one)(x0s)

    qbar = np.asarray(norms(x0s))
    return np.asarray(ts), np.percentile(qbar, [5, 50, 95], axis=0)


def plot_loss(grad_history, grad_times, nm_history, batch, path):
    fig, (ax_sims, ax_time) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    best = np.minimum.accumulate(grad_history)
    sims = batch * np.arange(1, len(grad_history) + 1)
    ax_sims.semilogy(
        sims, grad_history, color="C0", alpha=0.35, label="Adam (train J per step)"
    )
    ax_sims.semilogy(sims, best, color="C0", label="Adam (best so far)")
    ax_time.semilogy(grad_times, best, color="C0", label="Adam")
    if nm_history:
        evals, secs, nm_best = np.asarray(nm_history).T
        ax_sims.semilogy(batch * evals, nm_best, color="C1", label="Nelder-Mead (best so far)")
        ax_time.semilogy(secs, nm_best, color="C1", label="Nelder-Mead")
    ax_sims.set(xlabel="closed-loop simulations run", ylabel="training cost J")
    ax_time.set(xlabel="wall time [s]", ylabel="training cost J")
    for ax in (ax_sims, ax_time):
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle("Gain tuning: gradient through the solve vs gradient-free")
    save(fig, path)


def plot_envelopes(before, after, path):
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for (ts, (lo, med, hi)), label, color in (
        (before, "paper gains", "C3"),
        (after, "tuned gains", "C0"),
    ):
        ax.fill_between(ts, lo, hi, color=color, alpha=0.2)
        ax.semilogy(ts, med, color=color, label=f"{label}: median, 5-95 % band")
    ax.set(
        xlabel="time [s]",
        ylabel=r"$\|\bar q(t)\|$ [rad]",
        title="Held-out tracking error before and after tuning",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    save(fig, path)


def run_tuning(
    out,
    *,
    steps=200,
    batch=64,
    heldout=256,
    seed=0,
    learning_rate=0.05,
    horizon=20.0,
    resume=None,
    baseline=True,
    progress=True,
) -> dict:
    """The paper's 2R case: tune from the paper's gains and write DIR/tuning.json etc."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    system, trajectory = planar_2r(), paper_trajectory()
    controller = AdaptivePH(system, trajectory, paper_gains())
    cost = TuningCost(horizon=horizon)
    times, start = [], time.perf_counter()
    checkpoint_dir = out if resume is None else pathlib.Path(resume)
    result = tune(
        system,
        controller,
        steps=steps,
        train_batch=batch,
        heldout_batch=heldout,
        seed=seed,
        cost=cost,
        learning_rate=learning_rate,
        checkpoint_dir=checkpoint_dir,
        resume=resume is not None,
        progress=progress,
        callback=lambda step, value: times.append(time.perf_counter() - start),
    )
    report = result.to_json()
    key_train, key_heldout = jax.random.split(jax.random.PRNGKey(seed))
    x_heldout = sample_initial_states(system, controller, cost, heldout, key_heldout)
    nm_history = []
    if baseline:
        from ._gradient_free import nelder_mead_tune
        from ._tuning import PositiveGains

        x_train = sample_initial_states(system, controller, cost, batch, key_train)
        params0 = PositiveGains.from_gains(controller.gains)
        nm_params, nm_history = nelder_mead_tune(
            params0, system, controller, x_train, cost, max_evals=max(steps, 1)
        )
        nm_heldout, _ = batch_cost(nm_params, system, controller, x_heldout, cost)
        report["baseline"] = {
            "method": "Nelder-Mead (scipy, adaptive) in log-gain space, same training batch",
            "evaluations": len(nm_history),
            "simulations": len(nm_history) * batch,
            "wall_time_s": nm_history[-1][1] if nm_history else 0.0,
            "train_best": nm_history[-1][2] if nm_history else None,
            "heldout_final": float(nm_heldout),
            "final_gains": nm_params.to_gains().diagonals(),
        }
    report["gradient"] = {
        "method": "Adam on log-gains, gradient by RecursiveCheckpointAdjoint",
        "simulations": steps * batch,
        "wall_time_s": result.wall_time_s,
        "train_best": float(np.min(result.loss_history)) if result.loss_history else None,
    }
    (out / "tuning.json").write_text(json.dumps(report, indent=2) + "\n")
    if result.loss_history:
        grad_times = (
            np.asarray(times)
            if len(times) == len(result.loss_history)
            else (np.linspace(0, result.wall_time_s, len(result.loss_history)))
        )
        plot_loss(
            np.asarray(result.loss_history), grad_times, nm_history, batch, out / "loss.png"
        )
    before = error_envelope(system, controller, controller.gains, x_heldout, horizon)
    after = error_envelope(system, controller, result.params.to_gains(), x_heldout, horizon)
    plot_envelopes(before, after, out / "envelope.png")
    return report


def add_parser(sub) -> None:
    from ._cli import positive, positive_int

    p = sub.add_parser("tune", help="tune Kp, Kd, Ka by gradient descent through the solve")
    p.add_argument("--steps", type=positive_int, default=200, help="optimizer steps")
    p.add_argument("--batch", type=positive_int, default=64, help="training batch size")
    p.add_argument("--heldout", type=positive_int, default=256, help="held-out batch size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=positive, default=0.05, help="Adam learning rate")
    p.add_argument("--t1", type=positive, default=20.0, metavar="SECONDS", help="horizon T")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--resume", metavar="DIR", help="continue from the checkpoint in DIR")
    p.add_argument("--no-baseline", action="store_true", help="skip Nelder-Mead")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_run)


def _run(args) -> int:
    start = time.perf_counter()
    report = run_tuning(
        args.out,
        steps=args.steps,
        batch=args.batch,
        heldout=args.heldout,
        seed=args.seed,
        learning_rate=args.lr,
        horizon=args.t1,
        resume=args.resume,
        baseline=not args.no_baseline,
        progress=not args.no_progress,
    )
    j0, j1 = report["heldout"]["initial"], report["heldout"]["final"]
    print(f"held-out J: {j0:.5g} -> {j1:.5g} ({100 * (1 - j1 / j0):.1f} % lower)")
    for name in ("kp", "kd", "ka"):
        print(
            f"  {name}: {np.round(report['initial_gains'][name], 3).tolist()} -> "
            f"{np.round(report['final_gains'][name], 3).tolist()}"
        )
    if "baseline" in report:
        b = report["baseline"]
        print(
            f"Nelder-Mead, {b['simulations']} simulations: held-out J {b['heldout_final']:.5g}"
            f" in {b['wall_time_s']:.1f} s (Adam: {report['gradient']['wall_time_s']:.1f} s)"
        )
    print(
        f"wrote {args.out}/tuning.json loss.png envelope.png "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0
