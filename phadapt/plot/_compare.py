"""The comparison figure: error envelopes, ISE and peak torque per controller."""

import numpy as np

from .._batch import LABELS, Comparison
from .._sim import Status
from ._figure import plt


def plot_comparison(comparison: Comparison):
    """Median and 5-95 % band of ``||qbar||(t)`` per controller; ISE and peak torque.

    **Arguments:**

    - `comparison`: a `Comparison`.

    **Returns:** a matplotlib ``Figure`` (save it with `phadapt.plot.save`).
    """
    fig, ax = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    ts = comparison.ts
    data_ise, data_u = [], []
    for name in comparison.names:
        m = comparison.metrics[name]
        ok = m["status"] == Status.SUCCESS
        if ok.any():
            lo, mid, hi = np.percentile(m["qbar_norm"][ok], (5, 50, 95), axis=0)
            (line,) = ax[0].semilogy(ts, mid, label=LABELS.get(name, name))
            ax[0].fill_between(ts, lo, hi, color=line.get_color(), alpha=0.15)
        data_ise.append(m["ise"][ok])
        data_u.append(m["peak_torque"][ok])
    ax[0].axhline(comparison.settle_tol, color="0.5", ls=":", lw=0.8)
    ax[0].set(xlabel="time [s]", ylabel=r"$\|\bar q\|$ [rad]", title="tracking error")
    ax[0].legend(fontsize=8)
    short = list(comparison.names)
    ax[1].boxplot(data_ise, tick_labels=short)
    ax[1].set(yscale="log", ylabel=r"$\int \|\bar q\|^2 dt$", title="integral squared error")
    ax[2].boxplot(data_u, tick_labels=short)
    ax[2].set(ylabel=r"$\max_t \max_i |u_i|$", title="peak torque")
    for a in ax:
        a.grid(alpha=0.3)
    for a in ax[1:]:
        a.tick_params(axis="x", rotation=30)
    return fig
