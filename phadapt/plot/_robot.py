"""Figures of the before-the-robot studies (`phadapt.paper.drift_study`)."""

from ._figure import plt


def plot_drift(study: dict):
    """Parameter drift: the estimate error ``||theta_hat - theta||(t)`` (top) and the
    tracking error ``||qbar||(t)`` (bottom, log scale) of each law, one column per
    scenario of `phadapt.paper.drift_study` (the README's drift figure).

    **Arguments:**

    - `study`: the result of `phadapt.paper.drift_study`.

    **Returns:** a matplotlib `Figure`.
    """
    fig, axes = plt.subplots(
        2, len(study), figsize=(4.8 * len(study), 6), squeeze=False, constrained_layout=True
    )
    for col, (ref, laws) in enumerate(study.items()):
        for law, r in laws.items():
            axes[0, col].plot(r["ts"], r["estimate_error"], label=law)
            axes[1, col].semilogy(r["ts"], r["qbar_norm"] + 1e-12, label=law, lw=0.6)
        axes[0, col].set_title(ref, fontsize=9)
        axes[0, col].set_ylabel("||theta_hat - theta||")
        axes[1, col].set_ylabel("||qbar|| [rad]")
        axes[1, col].set_xlabel("t [s]")
        axes[0, col].legend()
    return fig
