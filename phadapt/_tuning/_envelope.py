"""The tracking-error envelope of a set of initial states under given gains."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_integer
from .._compile import host_checked_jit
from .._controllers import Gains
from .._sim import solve_on_lanes
from ._cost import TuningCost
from ._members import as_members
from ._options import tuning_options


def error_envelope(system, controller, gains, x0s, horizon, num=201, *, options=None):
    """Median and 5-95 % band of ``||qbar(t)||`` over a batch of initial states.

    **Arguments:**

    - `system`, `controller`: the closed loop; `gains`: the gains to use.
    - `x0s`: the members: a `TuningMembers` (`sample_members`) or flat initial states
      (`sample_initial_states`) with the system's real parameters.
    - `horizon`: [s]; `num`: save points.
    - `options`: a `SolverOptions` (``None``: ``solver_options("tuning")``).

    **Returns:** ``(ts, bands)``: the save times and a ``(3, len(ts))`` array of the 5th,
    50th and 95th percentiles.

    **Raises:** `ValueError` for a `horizon` that is not positive and finite, a `num` that
    is not an integer >= 2, `gains` that are not a `Gains`, or `x0s` that are not a batch
    of initial states of this closed loop.
    """
    TuningCost(horizon=horizon)  # refuses a horizon that is not positive
    options = tuning_options(options)
    if not is_integer(num) or num < 2:
        raise ValueError(f"`num` must be an integer >= 2, got {num!r}.")
    if not isinstance(gains, Gains):
        raise ValueError(f"`gains` must be a phadapt.Gains, got {type(gains).__name__}.")
    members = as_members(system, controller, x0s)
    controller = eqx.tree_at(lambda c: c.gains, controller, gains)
    ts = jnp.linspace(0.0, horizon, num)
    qbar = np.asarray(_error_norms(system, controller, members, ts, options))
    return np.asarray(ts), np.percentile(qbar, [5, 50, 95], axis=0)


@host_checked_jit
def _error_norms(system, controller, members, ts, options):
    # One compile per system and controller type: new gains or states reuse it.
    def one(x0, theta):
        sol = solve_on_lanes(system.with_real(theta), controller, x0, ts, options=options)
        return jnp.linalg.norm(sol.qbar, axis=1)

    return jax.vmap(one)(members.x0, members.theta)
