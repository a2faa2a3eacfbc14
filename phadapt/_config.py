"""What importing phadapt sets for the whole process, in one place.

- **float64** (``jax_enable_x64``): the certificates (the energy balance (38), the bound
  (45)) are read to ~1e-10. Opt out with ``PHADAPT_ENABLE_X64=0`` before the import (or
  ``jax.config.update("jax_enable_x64", False)`` after it); `simulate` then warns that
  its certificates are only as good as float32.
- **One XLA host device per core** (``jax_num_cpu_devices``): XLA:CPU runs one compiled
  program on one host device, and `monte_carlo` splits each chunk over
  ``jax.devices()``; JAX's default single device would leave all cores but one idle.
  Left alone where the user chose already: ``jax_num_cpu_devices`` set,
  ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``, or
  ``PHADAPT_CPU_DEVICES`` in the environment (a number; ``0`` keeps JAX's default).
  `phadapt.use_cpu_devices` changes it later, before the first computation.
- **No XLA:CPU Eigen thread pool** (``--xla_cpu_multi_thread_eigen=false`` added to
  ``XLA_FLAGS`` unless it names the flag): that pool has been seen to stall for good on
  these batches (every thread idle; benchmarks/README.md), and the closed loops are
  elementwise code that does not use it.

XLA reads its flags and device count when the backend starts, so all of this happens
at import, before any computation; the command line, the Python API and the benchmarks
then run with the same configuration. phadapt's own programs are further compiled with
XLA:CPU's classic emitters, per program (``compiler_options``, phadapt/_compile.py);
the user's programs keep XLA's defaults.
"""

import os
import sys

import jax

from ._compat import backend_started
from ._devices import ENV_VAR as DEVICES_ENV_VAR, use_cpu_devices

#: Environment variable that turns float64 off when it says ``0``, ``false`` or ``no``.
X64_ENV_VAR = "PHADAPT_ENABLE_X64"


def _enable_x64() -> None:
    if os.environ.get(X64_ENV_VAR, "1").strip().lower() not in ("0", "false", "no"):
        jax.config.update("jax_enable_x64", True)


def _avoid_xla_cpu_stalls() -> None:
    """``--xla_cpu_multi_thread_eigen=false`` in ``XLA_FLAGS`` unless the user set it, and
    only before the backend starts."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags and not backend_started():
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false".strip()


def _one_device_per_core() -> None:
    wanted = os.environ.get(DEVICES_ENV_VAR)
    if wanted is not None:
        try:
            count = int(wanted)
        except ValueError:
            raise ValueError(f"{DEVICES_ENV_VAR} must be an integer, got {wanted!r}.") from None
        if count > 0:
            use_cpu_devices(count)
        return
    if jax.config.jax_num_cpu_devices >= 0:
        return
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if not backend_started():
        use_cpu_devices()


def configure_process() -> None:
    """Float64, no Eigen pool and one device per core, unless the user chose otherwise
    (see the module docstring). Called once, by ``import phadapt``."""
    _enable_x64()
    _avoid_xla_cpu_stalls()
    _one_device_per_core()


_said_float32 = []


def command_precision() -> str:
    """The float precision a command computes in, ``"float64"`` or ``"float32"`` (for
    its report); float32 is said once on stderr, since its certificates are not read."""
    if jax.config.jax_enable_x64:
        return "float64"
    if not _said_float32:
        _said_float32.append(True)
        print(
            f"phadapt: warning: float64 is off ({X64_ENV_VAR}=0 or jax_enable_x64 "
            "turned off): computing in float32, and the certificates (38) and (45) are "
            "not checked at that precision.",
            file=sys.stderr,
        )
    return "float32"
