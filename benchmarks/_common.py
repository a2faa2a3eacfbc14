"""What every benchmark shares: the case's constants, timing, the environment line and
atomic file writes (a stopped run leaves no half-written file)."""

import json
import math
import os
import pathlib
import platform
import time

HERE = pathlib.Path(__file__).resolve().parent

T1 = 40.0
NUM_SAVE = 41
RTOL, ATOL = 1e-6, 1e-8  # phadapt's Tsit5 + PID at the Monte Carlo defaults
RK4_STEP = 1.0 / 64.0  # the largest power-of-two step whose worst member is within 1e-6
ACCURACY = 1e-6
SAMPLE_RATE = 1000.0  # Hz: the sampled-data row (phadapt Deployment vs numba ZOH RK4)


def best_of(fn, repeats):
    """``(min seconds, last output)`` over `repeats` calls of ``fn()``."""
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def environment():
    """The versions, devices and load that a row's numbers came from (numba's where it is
    installed: the GPU check runs without the [bench] extra)."""
    import diffrax
    import equinox
    import jax
    import numpy as np
    import scipy

    try:
        import numba
    except ModuleNotFoundError:
        numba = None

    return {
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "numba": None if numba is None else numba.__version__,
        "scipy": scipy.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "numba_threads": None if numba is None else numba.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "loadavg_at_start": os.getloadavg(),
    }


def write_bytes(path, data: bytes) -> pathlib.Path:
    """`data` at `path`, through a temporary file beside it and ``os.replace``."""
    path = pathlib.Path(path)
    partial = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        partial.write_bytes(data)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)  # gone after the replace; left only by a failure
    return path


def write_text(path, text: str) -> pathlib.Path:
    return write_bytes(path, text.encode())


def _finite_or_none(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    return obj


def write_json(path, obj, *, strict=False) -> pathlib.Path:
    """`obj` as JSON at `path`: the runner's compact form (anything else as its `str`),
    or with `strict` standard JSON (non-finite floats as null) as `tuning.py` keeps it."""
    if strict:
        text = json.dumps(_finite_or_none(obj), indent=2, allow_nan=False) + "\n"
    else:
        text = json.dumps(obj, indent=1, default=str)
    return write_text(path, text)


def save_figure(fig, path, dpi=120) -> pathlib.Path:
    """A matplotlib figure at `path` (its format from the suffix), then closed."""
    import io

    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, dpi=dpi, format=pathlib.Path(path).suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return write_bytes(path, buffer.getvalue())
