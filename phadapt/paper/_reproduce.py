"""Reproduce the paper's Sec. IV example: Figures 2-4 and a numeric summary."""

import os
import pathlib

import numpy as np

from .._controllers import (
    PAPER_KA,
    PAPER_KD,
    PAPER_KP,
    AdaptivePH,
    Gains,
    NominalTracking,
    paper_trajectory,
)
from .._io import save_figure, write_json
from .._sim import ClosedLoopSolution, simulate_each
from .._systems import planar_2r
from ..plot import plot_estimates, plot_tracking_errors


def _errors_summary(sol: ClosedLoopSolution) -> dict:
    qbar = np.asarray(sol.qbar)
    return {
        "qbar_min": qbar.min(axis=0).tolist(),
        "qbar_max": qbar.max(axis=0).tolist(),
        "qbar_final": qbar[-1].tolist(),
    }


def paper_numbers(nominal: ClosedLoopSolution, adaptive: ClosedLoopSolution) -> dict:
    """The summary.json content of `reproduce`: error ranges and final errors of both laws,
    final estimates, H(0) and H(T) of (36), the largest residual of (38) and the integral
    ``int ||ybar||^2`` against the bound (45).

    **Arguments:**

    - `nominal`, `adaptive`: the two `ClosedLoopSolution`s.

    **Returns:** a JSON-ready dict.
    """
    est = np.asarray(adaptive.estimates[-1])
    return {
        "nominal": _errors_summary(nominal),
        "adaptive": {
            **_errors_summary(adaptive),
            "estimates_final": dict(zip(adaptive.parameter_names, est.tolist(), strict=True)),
            "lyapunov_initial": float(adaptive.lyapunov[0]),
            "lyapunov_final": float(adaptive.lyapunov[-1]),
            "energy_balance_residual": float(np.max(np.abs(adaptive.energy_residual))),
            "ybar_l2_squared": float(adaptive.ybar_l2_squared[-1]),
            "l2_bound": float(adaptive.l2_bound),
        },
    }


def reproduce(
    out,
    *,
    t1: float = 40.0,
    q0=(0.0, 0.0),
    p0=(0.0, 0.0),
    kp=PAPER_KP,
    kd=PAPER_KD,
    ka=PAPER_KA,
    num_save: int = 2001,
    run_id: str | None = None,
) -> dict:
    """Run the nominal (30) and adaptive (33)-(34) closed loops of Sec. IV and write
    ``fig2.png``, ``fig3.png``, ``fig4.png`` and ``summary.json`` (`phadapt reproduce`).

    **Arguments:**

    - `out`: the output folder (created).
    - `t1`: the horizon [s] (40).
    - `q0`, `p0`: the initial state (zeros, the paper's).
    - `kp`, `kd`, `ka`: the gain diagonals (the paper's).
    - `num_save`: saved points (2001).
    - `run_id`: written into ``summary.json`` when given (`phadapt._io.RunFolder`).

    **Returns:** the summary dict (`paper_numbers`).

    **Raises:** `ValueError` for an empty `out`, and as `simulate` and `Gains.diagonal`.
    """
    if not isinstance(out, str | os.PathLike) or not os.fspath(out):
        raise ValueError(f"`out` must name a folder, got {out!r}.")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    system = planar_2r()
    trajectory = paper_trajectory()
    gains = Gains.diagonal(kp, kd, ka)
    kwargs = dict(q0=q0, p0=p0, t1=t1, num_save=num_save)
    # Both laws in one program, compiled once for one evaluation (LLVM unoptimised): the
    # compile saves more than the slower run costs; the same numbers to rounding.
    laws = NominalTracking(system, trajectory, gains), AdaptivePH(system, trajectory, gains)
    nominal, adaptive = simulate_each(system, laws, compile_once=True, **kwargs)
    save_figure(
        plot_tracking_errors(nominal, "Fig. 2: tracking errors without adaptation"),
        out / "fig2.png",
    )
    save_figure(
        plot_tracking_errors(adaptive, "Fig. 3: tracking errors with adaptation"),
        out / "fig3.png",
    )
    save_figure(
        plot_estimates(adaptive, system.real, "Fig. 4: parameter estimates"), out / "fig4.png"
    )
    summary = paper_numbers(nominal, adaptive)
    if run_id is not None:
        summary["run_id"] = run_id
    write_json(out / "summary.json", summary)
    return summary


def format_summary(summary: dict) -> str:
    """A short plain-text table of the summary (what `phadapt reproduce` prints).

    **Arguments:**

    - `summary`: the dict of `paper_numbers`.

    **Returns:** the table, a string.
    """

    def vec(v):
        return "[" + ", ".join(f"{x:+.3e}" for x in v) + "]"

    lines = [f"{'':22s}{'nominal':>32s}  {'adaptive':>32s}"]
    for key in ("qbar_min", "qbar_max", "qbar_final"):
        lines.append(
            f"{key + ' [rad]':22s}{vec(summary['nominal'][key]):>32s}  "
            f"{vec(summary['adaptive'][key]):>32s}"
        )
    a = summary["adaptive"]
    est = ", ".join(f"{k}={v:.4f}" for k, v in a["estimates_final"].items())
    lines += [
        f"estimates_final       {est}",
        f"lyapunov H(0) -> H(T) {a['lyapunov_initial']:.4e} -> {a['lyapunov_final']:.4e}",
        f"energy residual (38)  {a['energy_balance_residual']:.3e}",
        f"int ||ybar||^2        {a['ybar_l2_squared']:.6f}  <=  bound (45) {a['l2_bound']:.6f}",
    ]
    return "\n".join(lines)
