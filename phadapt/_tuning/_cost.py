"""The tuning cost J: what is minimized (weights, horizon, torque limits, the members'
distribution), which every tuning result records; how it is solved is the
`SolverOptions` passed as ``options=``."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .._sim import Deployment, SolverOptions
from ._options import describe_options, tuning_options


@dataclasses.dataclass(frozen=True)
class TuningCost:
    """The tuning cost, written into every result. Per member ``i``::

        J_i = (1/T) int_0^T ||qbar||^2 dt + w_u E_i + w_lim P_i,     J = mean_i J_i

    - without `torque_limits`: ``E_i = (1/T) int ||u||^2 dt`` (a state of the ODE, exact
      to the solver tolerance) and ``P_i = 0``;
    - with `torque_limits` ``tau``: the effort the gains add, relative to the limits,
      ``E_i = (1/T) int sum_j ((u_j - u_ref_j) / tau_j)^2 dt`` with ``u_ref`` the torque
      the desired motion needs under the member's real model (`inverse_dynamics`: gravity
      and the motion's own inertia, which no gain changes, do not count), and the
      penalty ``P_i = (1/T) int sum_j max(0, |u_j| / tau_j - 1)^2 dt`` on the commanded
      torque beyond the limits; both by the trapezoid rule on a grid of `save_rate`
      points per second.

    Members: ``qbar(0)`` uniform in ``[-q0_spread, q0_spread]^k`` around ``q_d(0)``,
    ``p(0) = p0``, ``zhat(0) = 0`` and the system's real parameters; or, with a
    `sampler` (as `phadapt.monte_carlo` takes one: `UniformSampler`, a robot case's
    payload sampler), each member's initial state and real parameters from its draw, so
    the gains are tuned for the distribution of plants the user expects.

    **Arguments:**

    - `horizon`: ``T`` [s] (20).
    - `control_weight`: ``w_u`` (1e-4).
    - `q0_spread`: [rad] (0.5); `p0`: the initial momentum (0). Unused with a `sampler`.
    - `sampler`: a `phadapt.Sampler`, or ``None`` (the default above).
    - `torque_limits`: per joint [N m], or ``None``.
    - `limit_weight`: ``w_lim`` (100: a torque 10 % over its limit costs as much as a
      tracking error of 0.1 rad).
    - `save_rate`: grid points per second for ``E`` and ``P`` with limits (50).

    How the closed loop is solved is not part of the cost: `tune` and its helpers take a
    `SolverOptions` as ``options=`` (default ``solver_options("tuning")``).

    **Raises:** `ValueError` for a `horizon` or `save_rate` that is not a positive finite
    number, a weight or `q0_spread` that is negative or not finite, a `p0` that is not
    finite, `torque_limits` that are not positive finite numbers, or a `sampler` that is
    not callable.
    """

    horizon: float = 20.0
    control_weight: float = 1e-4
    q0_spread: float = 0.5
    p0: float = 0.0
    sampler: object = None
    torque_limits: tuple[float, ...] | None = None
    limit_weight: float = 100.0
    save_rate: float = 50.0

    def __post_init__(self):
        for name, least, strict in (
            ("horizon", 0.0, True),
            ("save_rate", 0.0, True),
            ("control_weight", 0.0, False),
            ("limit_weight", 0.0, False),
            ("q0_spread", 0.0, False),
            ("p0", -math.inf, False),
        ):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"`{name}` must be a number, got {value!r}.") from None
            above = number > least if strict else number >= least
            if not (math.isfinite(number) and above):
                bound = (
                    "positive and finite"
                    if strict
                    else "finite" + (" and >= 0" if least == 0 else "")
                )
                raise ValueError(f"`{name}` must be {bound}, got {value!r}.")
        if self.sampler is not None and not callable(self.sampler):
            raise ValueError(
                "`sampler` must be a phadapt.Sampler (sampler(key, index, system, "
                f"controller) -> Sample), got {type(self.sampler).__name__}."
            )
        if self.torque_limits is not None:
            try:
                limits = np.asarray(self.torque_limits, float).reshape(-1)
            except (TypeError, ValueError):
                limits = np.array([np.nan])
            if limits.size == 0 or not np.all(np.isfinite(limits) & (limits > 0)):
                raise ValueError(
                    f"`torque_limits` must be positive finite numbers, got {self.torque_limits!r}."
                )
            object.__setattr__(self, "torque_limits", tuple(float(v) for v in limits))

    def identity(self) -> dict:
        """Every field as JSON-safe values (a checkpoint compares them on resume)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["sampler"] = None if self.sampler is None else repr(self.sampler)
        out["torque_limits"] = None if self.torque_limits is None else list(self.torque_limits)
        return out

    def describe(
        self, train_batch: int, heldout_batch: int, options: SolverOptions | None = None
    ) -> dict:
        """The cost as ``tuning.json`` records it, with the `options` it was solved with
        (``None``: ``solver_options("tuning")``)."""
        limited = self.torque_limits is not None
        effort = (
            "E = (1/T) int sum_j ((u_j - u_ref_j) / tau_j)^2 dt, "
            "P = (1/T) int sum_j max(0, |u_j| / tau_j - 1)^2 dt (trapezoid, "
            f"{self.save_rate:g} points/s)"
            if limited
            else "E = (1/T) int ||u||^2 dt, P = 0"
        )
        members = (
            {
                "qbar0": f"uniform in [-{self.q0_spread}, {self.q0_spread}]^k rad",
                "p0": f"{self.p0} (all joints)",
                "zhat0": "0",
                "parameters": "the system's real parameters",
            }
            if self.sampler is None
            else {"sampler": repr(self.sampler), "zhat0": "0"}
        )
        return {
            "formula": "J = mean_i [(1/T) int_0^T ||qbar||^2 dt + w_u E_i + w_lim P_i]",
            "effort": effort,
            "T": self.horizon,
            "w_u": self.control_weight,
            "w_lim": self.limit_weight if limited else 0.0,
            "torque_limits": None if not limited else list(self.torque_limits),
            "train_batch": train_batch,
            "heldout_batch": heldout_batch,
            "distributions": members,
            "solver": describe_options(tuning_options(options)),
        }

    def save_times(self, deployment: Deployment | None = None):
        """The grid of the effort terms: ``[0, T]`` without torque limits, else
        `save_rate` points per second (a whole number of samples apart when sampled)."""
        if self.torque_limits is None:
            return jnp.array([0.0, self.horizon])
        intervals = max(1, round(self.horizon * self.save_rate))
        if deployment is not None and deployment.sample_rate is not None:
            samples = round(self.horizon * deployment.sample_rate)
            intervals = min(intervals, samples)
            while samples % intervals:
                intervals -= 1
        return jnp.linspace(0.0, self.horizon, intervals + 1)
