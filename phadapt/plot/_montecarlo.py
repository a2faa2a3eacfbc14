"""Monte Carlo figures: |qbar|(t) envelopes, settling times, final estimates, Sec. V sweep."""

import numpy as np

from .._batch import MonteCarloResult, envelope
from ._figure import figure, plt


def plot_envelope(results: dict[str, MonteCarloResult], ax=None):
    """Median and 5-95 % band of ``||qbar||(t)`` over the successful members, per run, on a
    log scale. A run with no successful member is named in the legend as failed and not
    drawn.

    **Arguments:**

    - `results`: ``{label: MonteCarloResult}``, e.g. ``{"adaptive": ..., "nominal": ...}``.
    - `ax`: an existing matplotlib axes to draw into (default: a new figure).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    fig, ax = figure(ax)
    ax.set_yscale("log")
    drawn = 0
    for label, res in results.items():
        succeeded = int(res.succeeded.sum())
        if not succeeded:  # nothing to draw: say so in the legend, not as a flat line
            ax.plot([], [], " ", label=f"{label}: all {res.n} members failed")
            continue
        low, mid, high = envelope(res)
        (line,) = ax.plot(res.ts, mid, label=f"{label} median (n={succeeded})")
        ax.fill_between(res.ts, low, high, color=line.get_color(), alpha=0.25, lw=0)
        drawn += 1
    tol = next(iter(results.values())).settle_tol
    if not drawn:  # a scale to show the tolerance on
        ax.set_ylim(tol / 10, tol * 10)
    ax.axhline(tol, color="0.4", ls=":", lw=1, label=f"settling tolerance {tol:g} rad")
    ax.set(
        xlabel="time [s]",
        ylabel=r"$\|\bar q\|$ [rad]",
        title=r"Tracking-error envelope: median and 5-95 % band",
    )
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return fig


def plot_settling_histogram(result: MonteCarloResult, ax=None):
    """Histogram of the settling times of the successful members.

    **Arguments:**

    - `result`: a `MonteCarloResult`.
    - `ax`: an existing matplotlib axes to draw into (default: a new figure).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    fig, ax = figure(ax)
    times = result.settling_time[result.succeeded]
    settled = times[np.isfinite(times)]
    if settled.size:
        ax.hist(settled, bins=min(60, max(10, settled.size // 20)), color="C0", alpha=0.8)
    ax.set(
        xlabel=f"settling time [s] (||qbar|| stays <= {result.settle_tol:g} rad)",
        ylabel="members",
        title=(
            f"Settling times: {settled.size} settled, {times.size - settled.size} not "
            f"settled by t = {result.ts[-1]:g} s, {result.n - times.size} failed"
        ),
    )
    ax.grid(alpha=0.3)
    return fig


def plot_final_estimates(result: MonteCarloResult, nominal=None, max_points: int = 5000):
    """Final estimate against each member's real value, one panel per parameter.

    **Arguments:**

    - `result`: a `MonteCarloResult`.
    - `nominal`: the nominal values, drawn as dashed lines (optional).
    - `max_points`: at most this many members are drawn.

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    names = result.parameter_names
    fig, axes = plt.subplots(
        1, len(names), figsize=(3.2 * len(names), 3.4), constrained_layout=True, squeeze=False
    )
    ok = np.flatnonzero(result.succeeded)[:max_points]
    for j, (ax, name) in enumerate(zip(axes[0], names, strict=True)):
        real, est = result.params_real[ok, j], result.estimates_final[ok, j]
        ax.scatter(real, est, s=4, alpha=0.4, lw=0)
        lo = min(real.min(), est.min()) if ok.size else 0.0
        hi = max(real.max(), est.max()) if ok.size else 1.0
        ax.plot([lo, hi], [lo, hi], color="0.3", lw=0.8, label="estimate = real")
        if nominal is not None:
            ax.axhline(float(nominal[j]), color="C3", ls="--", lw=0.8, label="nominal")
        ax.set(xlabel=f"real {name}", ylabel=f"final estimate of {name}")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"Final parameter estimates at t = {result.ts[-1]:g} s ({ok.size} members)")
    return fig


def plot_sweep(sweeps: dict):
    """Sec. V: settling time, ``int ||qbar||^2`` and ``||qbar(t1)||`` against
    ``||qbar(0)||`` (median and 5-95 % over the directions), one line per sweep.
    Members not settled by ``t1`` are drawn at ``t1``.

    **Arguments:**

    - `sweeps`: ``{label: phadapt.paper.SweepResult}``.

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), constrained_layout=True)
    first = next(iter(sweeps.values())).result
    t1, tol = float(first.ts[-1]), first.settle_tol
    for label, sweep in sweeps.items():
        for ax, name in zip(axes, ("settling_time", "ise", "qbar_final_norm"), strict=True):
            low, mid, high = np.minimum(
                sweep.stats[name], t1 if name == "settling_time" else np.inf
            ).T
            (line,) = ax.plot(sweep.radii, mid, "o-", label=label)
            ax.fill_between(sweep.radii, low, high, color=line.get_color(), alpha=0.2, lw=0)
    axes[0].axhline(t1, color="0.4", ls=":", lw=1, label=f"not settled by t1 = {t1:g} s")
    xlabel = r"$\|\bar q(0)\|$ [rad]"
    axes[0].set(
        xlabel=xlabel, ylabel="settling time [s]", title=f"Settling time (tol {tol:g} rad)"
    )
    axes[1].set(
        xlabel=xlabel,
        ylabel=r"$\int \|\bar q\|^2 dt$",
        title="Integral squared error",
        yscale="log",
    )
    axes[2].set(
        xlabel=xlabel,
        ylabel=r"$\|\bar q(t_1)\|$ [rad]",
        title=f"Error left at t1 = {t1:g} s",
        yscale="log",
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig
