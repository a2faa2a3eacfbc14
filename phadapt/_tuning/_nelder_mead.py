"""A gradient-free baseline for gain tuning: Nelder-Mead in log-gain space (scipy)."""

import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from .._misc import is_integer
from ._gradient import PositiveGains, batch_cost, check_states


def nelder_mead_tune(params0: PositiveGains, system, controller, x0s, cost, max_evals: int):
    """Minimize the same batch cost with scipy's Nelder-Mead over the flattened raw gains:
    the gradient-free baseline of `tune`. Each evaluation simulates the whole batch once,
    as one forward pass of a gradient step.

    **Arguments:**

    - `params0`: the start, a `PositiveGains`.
    - `system`, `controller`, `x0s`, `cost`: as `batch_cost`.
    - `max_evals`: the budget of cost evaluations.

    **Returns:** ``(params, history)``: `history` has one ``(evaluations, seconds, best J)``
    row per cost evaluation, for plotting against the gradient method.

    **Raises:** `ValueError` for `params0` that are not a `PositiveGains`, a `max_evals`
    that is not a positive integer, or `x0s` that are not a batch of initial states of
    this closed loop (`batch_cost`).
    """
    if not isinstance(params0, PositiveGains):
        raise ValueError(f"`params0` must be a PositiveGains, got {type(params0).__name__}.")
    if not (is_integer(max_evals) and max_evals >= 1):
        raise ValueError(f"`max_evals` must be a positive integer, got {max_evals!r}.")
    check_states(system, controller, x0s)
    flat0, unravel = jax.flatten_util.ravel_pytree(params0)
    history, best, start = [], np.inf, time.perf_counter()

    def objective(flat):
        nonlocal best
        value, status = batch_cost(unravel(jnp.asarray(flat)), system, controller, x0s, cost)
        value = float(value)
        if not np.isfinite(value) or np.any(np.asarray(status) != 0):
            value = np.inf  # a failed solve is a bad point, not a crash
        best = min(best, value)
        history.append((len(history) + 1, time.perf_counter() - start, best))
        return value

    import scipy.optimize  # here, not at import: `import phadapt` need not load scipy

    result = scipy.optimize.minimize(
        objective,
        np.asarray(flat0),
        method="Nelder-Mead",
        options={"maxfev": max_evals, "xatol": 1e-6, "fatol": 1e-12, "adaptive": True},
    )
    return unravel(jnp.asarray(result.x)), history
