"""The tracking-error envelope of a set of initial states under given gains."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import host_checked_jit
from ._gradient import TuningCost, solve_for_cost


def error_envelope(system, controller, gains, x0s, horizon, num=201):
    """Median and 5-95 % band of ``||qbar(t)||`` over a batch of initial states.

    **Arguments:**

    - `system`, `controller`: the closed loop; `gains`: the gains to use.
    - `x0s`: flat initial states (`sample_initial_states`).
    - `horizon`: [s]; `num`: save points.

    **Returns:** ``(ts, bands)``: the save times and a ``(3, len(ts))`` array of the 5th,
    50th and 95th percentiles.
    """
    controller = eqx.tree_at(lambda c: c.gains, controller, gains)
    ts = jnp.linspace(0.0, horizon, num)
    qbar = np.asarray(_error_norms(system, controller, x0s, ts, TuningCost(horizon=horizon)))
    return np.asarray(ts), np.percentile(qbar, [5, 50, 95], axis=0)


@host_checked_jit
def _error_norms(system, controller, x0s, ts, cost):
    # One compile per system and controller type: new gains or states reuse it.
    def one(x0):
        return jnp.linalg.norm(solve_for_cost(system, controller, x0, ts, cost).qbar, axis=1)

    return jax.vmap(one)(x0s)
