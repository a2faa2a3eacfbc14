"""Figures of one closed-loop solution: tracking errors, estimates, energy (36)-(38)."""

import numpy as np

from .._sim import ClosedLoopSolution
from ._figure import figure, plt


def plot_tracking_errors(sol: ClosedLoopSolution, title: str, ax=None):
    """``qbar_i(t)`` per joint (the paper's Figures 2 and 3).

    **Arguments:**

    - `sol`: a `ClosedLoopSolution`.
    - `title`: the figure title.
    - `ax`: an existing matplotlib axes to draw into (default: a new figure).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    fig, ax = figure(ax)
    ts, qbar = np.asarray(sol.ts), np.asarray(sol.qbar)
    for i in range(qbar.shape[1]):
        ax.plot(ts, qbar[:, i], label=rf"$\bar q_{i + 1}$")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set(xlabel="time [s]", ylabel="tracking error [rad]", title=title)
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def plot_estimates(sol: ClosedLoopSolution, real, title: str = "Parameter estimates", ax=None):
    """Physical estimates (nominal + zhat) against their real values (paper Figure 4).

    **Arguments:**

    - `sol`: a `ClosedLoopSolution`.
    - `real`: the real parameter values (``system.real``).
    - `title`: the figure title.
    - `ax`: an existing matplotlib axes to draw into (default: a new figure).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).

    **Raises:** `ValueError` if `real` is not one value per estimated parameter.
    """
    real = np.asarray(real)
    if real.shape != (len(sol.parameter_names),):
        raise ValueError(
            f"`real` must hold one value per parameter {list(sol.parameter_names)}, got "
            f"shape {real.shape} (pass `system.real`)."
        )
    fig, ax = figure(ax)
    ts, est = np.asarray(sol.ts), np.asarray(sol.estimates)
    for i, name in enumerate(sol.parameter_names):
        (line,) = ax.plot(ts, est[:, i], label=rf"$\hat{{{name[0]}}}_{{{name[1:]}}}$")
        ax.axhline(real[i], color=line.get_color(), ls="--", lw=0.8)
    ax.set(xlabel="time [s]", ylabel="estimate", title=title + " (dashed: real values)")
    ax.legend(ncol=2)
    ax.grid(alpha=0.3)
    return fig


def plot_energy(sol: ClosedLoopSolution, ax=None):
    """H of eq. (36) (log scale) and the residual of eq. (38) along one solution.

    **Arguments:**

    - `sol`: a `ClosedLoopSolution`.
    - `ax`: an existing matplotlib axes to draw into (default: a new figure).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    if ax is None:
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), constrained_layout=True)
    else:
        fig = ax[0].figure
    ts = np.asarray(sol.ts)
    ax[0].semilogy(ts, np.asarray(sol.lyapunov))
    ax[0].set(xlabel="time [s]", ylabel="H, eq. (36)", title="Lyapunov function")
    ax[1].plot(ts, np.asarray(sol.energy_residual))
    ax[1].set(
        xlabel="time [s]",
        ylabel=r"$\dot H + \bar y^T (D + K_d) \bar y$",
        title="Energy balance residual, eq. (38)",
    )
    for a in ax:
        a.grid(alpha=0.3)
    return fig
