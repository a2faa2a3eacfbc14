"""Every use of JAX's and equinox's private API, in one place.

Each is here because no public API does the same; each degrades gracefully where the
private name is gone (tests/test_compat.py fails loudly then, so that a new JAX or
equinox release is noticed, not silently slower). No other module of phadapt imports
``jax._src`` or a private ``equinox._`` module (tests/test_architecture.py).
"""

import contextlib
import functools
import threading

#: ``(module, attribute)`` of each private name used here (tests/test_compat.py).
PRIVATE_NAMES = (
    ("jax._src.core", "trace_state_clean"),
    ("jax._src.xla_bridge", "_backends"),
    ("equinox._errors", "branched_error_if_impl"),
    ("equinox._errors", "branched_error_if_impl_jit"),
)

# JAX takes compile options only on a top-level jit and has no public test for "no
# trace is active"; an older or newer JAX without it counts as nested (default options).
try:
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:
    _trace_state_clean = None


def at_top_level() -> bool:
    """Whether no JAX trace is active in this thread."""
    return _trace_state_clean is not None and _trace_state_clean()


def backend_started() -> bool:
    """Whether a JAX backend runs already (its device count is then fixed). JAX has no
    public query that does not start the backend itself."""
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", None))


# equinox reads its error mode (EQX_ON_ERROR) once, at import, and diffrax's own checks
# take no mode: the only way to trace them in "nan" mode for one call is to swap the
# jitted check body that `eqx.error_if` calls.
@functools.cache
def _nan_mode_check():
    """equinox's jitted check body, traced in ``"nan"`` mode (its own trace cache, so the
    mode never leaks into checks traced outside `equinox_checks_as_nan`)."""
    import equinox as eqx
    import equinox._errors as errors

    def check(x, pred, index, msgs, *, on_error):
        on_error = "nan" if on_error == "default" else on_error
        return errors.branched_error_if_impl(x, pred, index, msgs, on_error=on_error)

    return eqx.filter_jit(check)


_nan_mode_lock = threading.Lock()
_nan_mode = {"users": 0, "saved": None}


@contextlib.contextmanager
def equinox_checks_as_nan():
    """Within this context, ``eqx.error_if`` checks traced (in any thread) make their
    value NaN instead of raising through a host callback. Left alone where equinox no
    longer has the hook."""
    import equinox._errors as errors

    if not hasattr(errors, "branched_error_if_impl_jit"):
        yield
        return
    # Counted, so that calls in several threads (the command line's comparison runs
    # alongside its main Monte Carlo) all trace in "nan" mode and the last one out
    # restores equinox's own function.
    with _nan_mode_lock:
        if not _nan_mode["users"]:
            _nan_mode["saved"] = errors.branched_error_if_impl_jit
            errors.branched_error_if_impl_jit = _nan_mode_check()
        _nan_mode["users"] += 1
    try:
        yield
    finally:
        with _nan_mode_lock:
            _nan_mode["users"] -= 1
            if not _nan_mode["users"]:
                errors.branched_error_if_impl_jit = _nan_mode["saved"]
