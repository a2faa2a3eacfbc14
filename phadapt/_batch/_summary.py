"""Statistics over the successful members, and the files of a Monte Carlo run."""

import os
import pathlib

import numpy as np

from .._checks import is_integer
from .._io import json_number, write_atomic, write_json
from .._sim import Status
from ._metrics import Metrics

# `result` below is a `MonteCarloResult`; `_result` imports this module, not the reverse.

#: Scalar metrics whose percentiles go into summary.json.
SCALAR_METRICS = (
    "ise",
    "qbar_max",
    "qbar_final_norm",
    "settling_time",
    "parameter_error_final_norm",
    "lyapunov_initial",
    "ybar_l2_squared",
    "l2_bound",
    "energy_residual",
    "control_effort",
    "peak_torque",
    "saturation_fraction_max",
    "estimate_error_max",
    "num_steps",
)
PERCENTILES = (5, 25, 50, 75, 95)


def _scalar_metric(result, name: str) -> np.ndarray:
    if name == "parameter_error_final_norm":
        return np.linalg.norm(result.parameter_error_final, axis=1)
    if name == "saturation_fraction_max":
        return np.max(result.saturation_fraction, axis=1)
    return np.asarray(getattr(result, name), float)


def percentiles(values: np.ndarray) -> dict:
    """min, p5..p95 (nearest rank: an unsettled member's inf stays inf), max, mean."""
    out = {"min": json_number(np.min(values))}
    for p in PERCENTILES:
        out[f"p{p}"] = json_number(np.percentile(values, p, method="nearest"))
    out["max"] = json_number(np.max(values))
    out["mean"] = json_number(np.mean(values))
    return out


def _json_list(values) -> list:
    return [json_number(x) for x in np.asarray(values, float)]


def _failed_members(result, max_listed: int) -> list[dict]:
    """Index, status and inputs of each failed member (a non-finite input as None)."""
    return [
        {
            "index": int(i),
            "status": Status(int(result.status[i])).name,
            "q0": _json_list(result.q0[i]),
            "p0": _json_list(result.p0[i]),
            "params_real": dict(
                zip(result.parameter_names, _json_list(result.params_real[i]), strict=True)
            ),
        }
        for i in result.failed_indices[:max_listed]
    ]


def summarize(result, max_listed: int = 1000) -> dict:
    """The content of summary.json: n, n_failed, the failed members (index, status, inputs),
    percentiles of each metric over the successful members only, and `info`.

    **Arguments:**

    - `result`: a `MonteCarloResult`.
    - `max_listed`: at most this many failed members are listed.

    **Returns:** a JSON-ready dict (also `MonteCarloResult.summary()`).

    **Raises:** `ValueError` if `max_listed` is not an integer >= 0.
    """
    if not (is_integer(max_listed) and max_listed >= 0):
        raise ValueError(f"`max_listed` must be an integer >= 0, got {max_listed!r}.")
    ok = result.succeeded
    counts = {s.name: int(np.sum(result.status == s)) for s in Status if s != Status.SUCCESS}
    summary = {
        "n": result.n,
        "n_failed": int(np.sum(~ok)),
        "failures_by_status": counts,
        "failed_members": _failed_members(result, max_listed),
        "failed_members_truncated": bool(np.sum(~ok) > max_listed),
        "settle_tol": result.settle_tol,
        "n_not_settled": int(np.sum(ok & ~np.isfinite(result.settling_time))),
        "l2_bound_violations": int(
            np.sum(ok & (result.ybar_l2_squared > result.l2_bound * (1 + 1e-6) + 1e-12))
        ),
        "percentiles": {},
        **result.info,
    }
    balance = result.info.get("balance", "exact")
    summary["certificate_holds"] = balance != "none"
    if balance == "none":
        # The bound (45) is not a guarantee here: count its exceedances, never as a
        # certificate's violations.
        summary["l2_bound_exceeded_not_a_guarantee"] = summary.pop("l2_bound_violations")
        summary["l2_bound_violations"] = None
    if np.any(ok):
        summary["percentiles"] = {
            name: percentiles(_scalar_metric(result, name)[ok]) for name in SCALAR_METRICS
        }
    return summary


#: Per-member arrays written to results.npz: every metric but the ``||qbar||(t)`` rows.
NPZ_FIELDS = tuple(name for name in Metrics.__dataclass_fields__ if name != "qbar_norm")


def envelope(result, quantiles=(5, 50, 95)) -> np.ndarray:
    """Percentiles of ``||qbar||(t)`` over the successful members.

    **Arguments:**

    - `result`: a `MonteCarloResult`.
    - `quantiles`: the percentiles (default 5, 50, 95).

    **Returns:** an array of shape ``(len(quantiles), len(result.ts))``.
    """
    norms = result.qbar_norm[result.succeeded]
    if norms.shape[0] == 0:
        return np.full((len(quantiles), result.ts.shape[0]), np.nan)
    return np.percentile(norms, quantiles, axis=0)


def save_results(result, out) -> pathlib.Path:
    """Write results.npz and summary.json into `out`; returns the folder.

    **Arguments:**

    - `result`: a `MonteCarloResult`.
    - `out`: the folder (created if missing).

    **Returns:** the folder, a ``pathlib.Path``.

    **Raises:** `ValueError` if `out` is empty or an existing file.
    """
    if not isinstance(out, str | os.PathLike) or not os.fspath(out):
        raise ValueError(f"`out` must name a folder, got {out!r}.")
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"`out` {str(out)!r} is a file, not a folder.")
    out.mkdir(parents=True, exist_ok=True)
    arrays = {name: getattr(result, name) for name in NPZ_FIELDS}
    env = envelope(result)
    arrays |= dict(
        ts=result.ts,
        parameter_names=np.asarray(result.parameter_names),
        qbar_norm_p5=env[0],
        qbar_norm_p50=env[1],
        qbar_norm_p95=env[2],
    )
    write_atomic(out / "results.npz", lambda f: np.savez(f, **arrays))
    write_json(out / "summary.json", summarize(result))
    return out
