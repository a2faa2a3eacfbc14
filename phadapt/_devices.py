"""One XLA host device per CPU core, so that batches use the whole machine by default.

XLA:CPU runs one compiled program on one host device; `monte_carlo` splits each chunk over
``jax.devices()``. JAX's default is a single CPU device, which leaves all cores but one
idle, so phadapt asks for one device per core through JAX's own ``jax_num_cpu_devices``
setting, which only takes effect before the backend starts. It is left alone where the
user chose already: ``jax_num_cpu_devices`` set, ``--xla_force_host_platform_device_count``
in ``XLA_FLAGS``, or ``PHADAPT_CPU_DEVICES`` in the environment (a number; ``0`` keeps
JAX's default).

For the same reason (XLA reads its flags when the backend starts) importing phadapt also
turns off XLA:CPU's multithreaded Eigen pool unless ``XLA_FLAGS`` names it: that pool has
been seen to stall for good on these batches (every thread idle; benchmarks/README.md),
and the closed loops are elementwise code that does not use it. The command line, the
Python API and the benchmarks therefore run with the same configuration.
"""

import os
import warnings

import jax

#: Environment variable that overrides the device count phadapt asks for.
ENV_VAR = "PHADAPT_CPU_DEVICES"


def cpu_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", None))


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
    if _backend_started():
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


def avoid_xla_cpu_stalls() -> None:
    """``--xla_cpu_multi_thread_eigen=false`` in ``XLA_FLAGS`` unless the user set it, and
    only before the backend starts (see the module docstring)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags and not _backend_started():
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false".strip()


def configure_at_import() -> None:
    """One device per core and no Eigen pool, unless the user chose otherwise (see the
    module docstring)."""
    avoid_xla_cpu_stalls()
    wanted = os.environ.get(ENV_VAR)
    if wanted is not None:
        try:
            count = int(wanted)
        except ValueError:
            raise ValueError(f"{ENV_VAR} must be an integer, got {wanted!r}.") from None
        if count > 0:
            use_cpu_devices(count)
        return
    if jax.config.jax_num_cpu_devices >= 0:
        return
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if not _backend_started():
        use_cpu_devices()
