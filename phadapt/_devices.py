"""The XLA host devices phadapt splits batches over: one per core by default (set at
import, phadapt/_config.py), changeable before the first computation."""

import os
import warnings

import jax

from ._compat import backend_started

#: Environment variable that overrides the device count phadapt asks for.
ENV_VAR = "PHADAPT_CPU_DEVICES"


def cpu_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def use_cpu_devices(count: int | None = None) -> int | None:
    """Ask JAX for `count` host devices (default: one per core) before its backend starts.

    Monte Carlo splits each chunk over ``jax.devices()``; this sets JAX's own
    ``jax_num_cpu_devices``, which only takes effect before the first computation.

    **Arguments:**

    - `count`: the number of CPU host devices (default: the cores this process may use).

    **Returns:** the count asked for, or None where nothing was changed (the backend is
    running already; if its device count differs, a warning says so).

    **Raises:** `ValueError` if `count` is not a positive integer.
    """
    if count is not None and (
        isinstance(count, bool) or not isinstance(count, int) or count < 1
    ):
        raise ValueError(f"The device count must be a positive integer, got {count!r}.")
    if count is None:
        count = cpu_cores()
    if backend_started():
        current = jax.local_device_count("cpu") if jax.default_backend() == "cpu" else None
        if current is not None and current != count:
            warnings.warn(
                f"JAX's CPU backend already runs with {current} device(s); phadapt cannot "
                f"change it to {count} now. Set {ENV_VAR}={count} (or call "
                "phadapt.use_cpu_devices) before the first JAX computation.",
                stacklevel=2,
            )
        return None
    jax.config.update("jax_num_cpu_devices", count)
    return count
