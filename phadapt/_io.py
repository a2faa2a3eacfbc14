"""Writing files so that nothing half-written is ever left behind.

Every file phadapt writes goes through `write_atomic`: the bytes go to a temporary file in
the same folder, which is flushed to disk and then renamed over the target (a rename within
one file system is atomic on POSIX and Windows), so a reader sees the old file or the new
one, never a mixture.
"""

import json
import math
import os
import pathlib
import tempfile
from collections.abc import Callable


def write_atomic(path, write: Callable[[object], None], *, binary: bool = True) -> pathlib.Path:
    """Call ``write(file)`` on a temporary file beside `path`, then rename it onto `path`."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path, text: str) -> pathlib.Path:
    """Write `text` to `path` atomically."""
    return write_atomic(path, lambda f: f.write(text.encode()))


def json_number(x):
    """A float for JSON, or None where it is not finite (JSON has no inf or NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_safe(obj):
    """`obj` with every non-finite float replaced by None, recursively."""
    if isinstance(obj, float):
        return json_number(obj)
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path, obj) -> pathlib.Path:
    """Write `obj` as strict JSON (non-finite floats as null), atomically."""
    return write_text(path, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def save_figure(fig, path, dpi: int = 130) -> pathlib.Path:
    """Save a matplotlib figure atomically and close it."""
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    try:
        return write_atomic(path, lambda f: fig.savefig(f, dpi=dpi, format=fmt))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
