"""Gain-tuning figures: the loss against simulations and time, envelopes before/after."""

import numpy as np

from ._figure import plt


def plot_tuning_loss(grad_history, grad_times, nm_history, batch: int):
    """Training cost against simulations run and wall time: Adam (best so far) and, if
    given, the Nelder-Mead history.

    **Arguments:**

    - `grad_history`: the training cost per Adam step; `grad_times`: their wall times.
    - `nm_history`: ``(evaluations, seconds, best J)`` rows of `phadapt.nelder_mead_tune`,
      or None.
    - `batch`: the batch size (simulations per step).

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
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
    return fig


def plot_tuning_envelopes(before, after):
    """Held-out ``||qbar(t)||`` envelopes (`phadapt.error_envelope`) before and after tuning.

    **Arguments:**

    - `before`, `after`: the envelopes of `phadapt.error_envelope`.

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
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
    return fig
