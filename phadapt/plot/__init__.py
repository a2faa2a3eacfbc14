"""Figures (matplotlib; headless-safe). Each function returns a ``Figure``; `save` writes
one atomically and closes it.

    import phadapt.plot
    fig = phadapt.plot.plot_tracking_errors(sol, "tracking errors")
    phadapt.plot.save(fig, "errors.png")
"""

from ._compare import plot_comparison as plot_comparison
from ._figure import save as save
from ._montecarlo import (
    plot_envelope as plot_envelope,
    plot_final_estimates as plot_final_estimates,
    plot_settling_histogram as plot_settling_histogram,
    plot_sweep as plot_sweep,
)
from ._robot import plot_drift as plot_drift
from ._solution import (
    plot_energy as plot_energy,
    plot_estimates as plot_estimates,
    plot_tracking_errors as plot_tracking_errors,
)
from ._tuning import (
    plot_tuning_envelopes as plot_tuning_envelopes,
    plot_tuning_loss as plot_tuning_loss,
)

__all__ = [
    "plot_comparison",
    "plot_drift",
    "plot_energy",
    "plot_envelope",
    "plot_estimates",
    "plot_final_estimates",
    "plot_settling_histogram",
    "plot_sweep",
    "plot_tracking_errors",
    "plot_tuning_envelopes",
    "plot_tuning_loss",
    "save",
]
