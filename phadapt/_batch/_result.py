"""`MonteCarloResult`: what a Monte Carlo run returns, per member."""

import pathlib

import equinox as eqx
import numpy as np

from .._sim import ClosedLoopSolution, Status
from ._metrics import Metrics
from ._summary import save_results, summarize


class MonteCarloResult(eqx.Module):
    """Per-member results of `monte_carlo` (numpy arrays, leading axis: member index).

    Each field of `metrics` is also an attribute of the result (``result.settling_time``
    is ``result.metrics.settling_time``); `summary()` gives the statistics of
    summary.json (`summarize`) and `save(out)` writes ``results.npz`` and
    ``summary.json``.

    **Fields:**

    - `ts`: the save times of ``||qbar||``.
    - `metrics`: a `Metrics` of numpy arrays.
    - `trajectory_indices`, `trajectories`: the members whose full `ClosedLoopSolution`
      was kept (leading axis: `trajectory_indices`), or None.
    - `parameter_names`: the columns of the parameter arrays.
    - `settle_tol`: the settling tolerance used [rad].
    - `info`: configuration and timings.
    """

    ts: np.ndarray
    metrics: Metrics
    trajectory_indices: np.ndarray
    trajectories: ClosedLoopSolution | None
    parameter_names: tuple[str, ...] = eqx.field(static=True)
    settle_tol: float = eqx.field(static=True)
    info: dict = eqx.field(static=True)

    def __getattr__(self, name):
        # Only reached when normal lookup fails: forward the per-member metrics.
        if name.startswith("__") or name == "metrics":
            raise AttributeError(name)
        if name in Metrics.__dataclass_fields__:
            return getattr(self.metrics, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    @property
    def succeeded(self) -> np.ndarray:
        return self.status == Status.SUCCESS

    @property
    def failed_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.succeeded)

    def summary(self, max_listed: int = 1000) -> dict:
        """n, n_failed, the failed members (index, status, inputs), percentiles of each
        metric over the successful members only, and `info` (timings, configuration)."""
        return summarize(self, max_listed)

    def save(self, out) -> pathlib.Path:
        """Write ``results.npz`` (per-member arrays) and ``summary.json`` into the folder
        `out` (`save_results`; `ValueError` if `out` is empty or a file)."""
        return save_results(self, out)
