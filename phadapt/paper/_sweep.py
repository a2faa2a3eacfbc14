"""The paper's Sec. V claim: "convergence becomes slower when qbar(0) != 0", tested by a
sweep of the initial error size ``||qbar(0)||`` against settling time and integral error."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._batch import MonteCarloResult, RadialSampler, monte_carlo
from .._controllers import AbstractController
from .._io import json_number
from .._systems import MechanicalSystem


class SweepResult(eqx.Module):
    """The Sec. V sweep of `initial_error_sweep`.

    **Fields:**

    - `radii`: the radii ``||qbar(0)||``.
    - `stats`: per radius (rows of each statistic), p5, median and p95 over the
      directions of `settling_time`, `ise`, `qbar_final_norm` and
      `parameter_error_final_norm`, over the successful members.
    - `result`: the `MonteCarloResult` of every member (row-major: radius, direction).
    - `velocity`: ``"p"`` or ``"ybar"``, as `RadialSampler`.
    """

    radii: np.ndarray
    stats: dict
    result: MonteCarloResult
    velocity: str = eqx.field(static=True)


SWEEP_METRICS = ("settling_time", "ise", "qbar_final_norm", "parameter_error_final_norm")


def _per_radius(result: MonteCarloResult, num_radii: int, name: str) -> np.ndarray:
    if name == "parameter_error_final_norm":
        values = np.linalg.norm(result.parameter_error_final, axis=1)
    else:
        values = np.asarray(getattr(result, name), float)
    values = np.where(result.succeeded, values, np.nan).reshape(num_radii, -1)
    # nearest rank keeps an unsettled member's inf; NaN (failed) members are ignored.
    return np.stack(
        [
            [
                np.nanpercentile(row, q, method="nearest") if np.any(~np.isnan(row)) else np.nan
                for row in values
            ]
            for q in (5, 50, 95)
        ],
        axis=1,
    )


def initial_error_sweep(
    system: MechanicalSystem,
    controller: AbstractController,
    radii=(0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0),
    num_directions: int = 16,
    *,
    velocity: str = "p",
    **kwargs,
) -> SweepResult:
    """Sec. V: settling time and ``int ||qbar||^2`` against ``||qbar(0)||``.

    Runs `monte_carlo` with a `RadialSampler` (``len(radii) * num_directions`` members).

    **Arguments:**

    - `system`, `controller`: the closed loop (e.g. the paper's 2R arm and `AdaptivePH`).
    - `radii`: at least two non-negative radii [rad].
    - `num_directions`: members per radius.
    - `velocity`: ``"p"`` (``p(0) = 0``) or ``"ybar"`` (``ybar(0) = 0``).
    - `**kwargs`: passed to `monte_carlo` (`t1`, `settle_tol`, `options`, `chunk`,
      `progress`...).

    **Returns:** a `SweepResult`.

    **Raises:** `ValueError` for bad `radii`, `num_directions` or `velocity`.
    """
    radii = np.asarray(radii, float)
    if radii.ndim != 1 or radii.size < 2 or np.any(radii < 0) or not np.all(np.isfinite(radii)):
        raise ValueError(f"`radii` must be >= 2 finite non-negative values, got {radii}.")
    if not (isinstance(num_directions, int) and num_directions >= 1):
        raise ValueError(f"`num_directions` must be a positive int, got {num_directions!r}.")
    if velocity not in ("p", "ybar"):
        raise ValueError(f'`velocity` must be "p" or "ybar", got {velocity!r}.')
    sampler = RadialSampler(jnp.asarray(radii), num_directions, velocity)
    kwargs.setdefault("progress", False)
    result = monte_carlo(
        system, controller, radii.size * num_directions, sampler=sampler, **kwargs
    )
    stats = {name: _per_radius(result, radii.size, name) for name in SWEEP_METRICS}
    return SweepResult(radii=radii, stats=stats, result=result, velocity=velocity)


def _json_list(values) -> list:
    return [json_number(x) for x in values]


def _spearman(x, y) -> float:
    """Spearman rank correlation (ties get their mean rank; inf ranks last)."""

    def ranks(v):
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=float)
        for value in np.unique(v):
            tie = v == value
            r[tie] = r[tie].mean()
        return r

    rx, ry = ranks(np.asarray(x, float)), ranks(np.asarray(y, float))
    if np.std(rx) == 0 or np.std(ry) == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def sec5_finding(sweep: SweepResult) -> dict:
    """Numbers behind the claim "convergence becomes slower when qbar(0) != 0" (Sec. V).

    "confirmed" when the median settling time at every radius > 0 exceeds the one at
    the smallest radius and the median grows with the radius (Spearman rho > 0.5 over
    all successful members); "refuted" when it does not grow (rho <= 0); otherwise
    "mixed".

    **Arguments:**

    - `sweep`: a `SweepResult`.

    **Returns:** a JSON-ready dict with the verdict, the rank correlations and the medians
    per radius.
    """
    res, radii = sweep.result, sweep.radii
    r_member = np.repeat(radii, res.n // radii.size)
    ok = res.succeeded
    median = sweep.stats["settling_time"][:, 1]
    rho_settle = _spearman(r_member[ok], res.settling_time[ok])
    rho_ise = _spearman(r_member[ok], res.ise[ok])
    slower_everywhere = bool(np.all(median[1:] > median[0]))
    if slower_everywhere and rho_settle > 0.5:
        verdict = "confirmed"
    elif rho_settle <= 0:
        verdict = "refuted"
    else:
        verdict = "mixed"
    return {
        "verdict": verdict,
        "velocity": sweep.velocity,
        "radii": radii.tolist(),
        "settling_time_median": _json_list(median),
        "settling_time_p5": _json_list(sweep.stats["settling_time"][:, 0]),
        "settling_time_p95": _json_list(sweep.stats["settling_time"][:, 2]),
        "ise_median": _json_list(sweep.stats["ise"][:, 1]),
        "qbar_final_norm_median": _json_list(sweep.stats["qbar_final_norm"][:, 1]),
        "parameter_error_final_norm_median": _json_list(
            sweep.stats["parameter_error_final_norm"][:, 1]
        ),
        "spearman_radius_settling_time": rho_settle,
        "spearman_radius_ise": rho_ise,
        "n_failed": int(np.sum(~ok)),
        "settle_tol": res.settle_tol,
        "t1": float(res.ts[-1]),
    }
