"""Small helpers shared by every layer."""

import collections
import contextlib
import functools
import threading

import jax


def is_concrete(*xs) -> bool:
    """Whether no leaf of `xs` is a tracer (so its values can be checked eagerly)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def package_version() -> str:
    """The version, defined once (``[project] version`` in pyproject.toml): the installed
    distribution's, or in a source checkout that is not installed, its pyproject.toml's.

    **Returns:** the version string (``"0+unknown"`` if neither is found).
    """
    import importlib.metadata
    import pathlib

    try:
        return importlib.metadata.version("phadapt")
    except importlib.metadata.PackageNotFoundError:
        pass
    pyproject = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        import tomllib

        return tomllib.loads(pyproject.read_text())["project"]["version"]
    except (OSError, KeyError, ValueError):
        return "0+unknown"


def warn_if_float32(where: str) -> None:
    """Warn that the certificates are only as good as float32 when ``jax_enable_x64`` is
    off (``PHADAPT_ENABLE_X64=0``, or turned off after importing phadapt).
    """
    if not jax.config.jax_enable_x64:
        import warnings

        warnings.warn(
            f"{where}: jax_enable_x64 is off, so this solve runs in float32 and its "
            "certificates (energy_residual (38), l2_bound (45)) hold only to float32 "
            "precision (~1e-6 relative), not ~1e-10. Unset PHADAPT_ENABLE_X64=0 or call "
            'jax.config.update("jax_enable_x64", True) before the first solve.',
            UserWarning,
            stacklevel=3,
        )


class BoundedCache(collections.OrderedDict):
    """A dict that forgets its oldest entry beyond `size` entries (caches keyed by the
    systems and controllers in use, which a long session may create many of)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        if len(self) > self.size:
            self.popitem(last=False)


def _user_chose_on_error() -> bool:
    import os

    return "EQX_ON_ERROR" in os.environ


@functools.cache
def _nan_mode_check():
    """equinox's jitted check body, traced in ``"nan"`` mode (its own trace cache, so the
    mode never leaks into checks traced outside `checks_without_callbacks`)."""
    import equinox as eqx
    import equinox._errors as errors

    def check(x, pred, index, msgs, *, on_error):
        on_error = "nan" if on_error == "default" else on_error
        return errors.branched_error_if_impl(x, pred, index, msgs, on_error=on_error)

    return eqx.filter_jit(check)


@contextlib.contextmanager
def checks_without_callbacks():
    """Trace equinox's runtime checks (``eqx.error_if``) in its ``"nan"`` mode.

    For calls whose inputs were checked on the host already: diffrax checks ``t0``,
    ``t1``, ``dt0`` and the save times with ``error_if``, which under jit is a host
    callback, and JAX's persistent compilation cache never stores a program holding one,
    so every invocation of a command would compile its solves again. In ``"nan"`` mode a
    check that fails makes its value NaN (the member is then flagged as failed) instead of
    raising. Left alone where the user set ``EQX_ON_ERROR`` themselves.
    """
    import equinox._errors as errors  # private: equinox has no public switch

    if _user_chose_on_error() or not hasattr(errors, "branched_error_if_impl_jit"):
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


_nan_mode_lock = threading.Lock()
_nan_mode = {"users": 0, "saved": None}


def host_checked_jit(fn):
    """``eqx.filter_jit(fn)``, traced under `checks_without_callbacks` when every array
    argument is concrete (called from the host, inputs validated there); inside another
    trace the checks keep the user's mode."""
    import equinox as eqx

    # Two compiled twins: their traces are cached, so one mode must not leak into the other.
    # (equinox caches per function object, hence the second, distinct wrapper).
    from_host = eqx.filter_jit(fn)
    in_trace = eqx.filter_jit(functools.wraps(fn)(lambda *args, **kwargs: fn(*args, **kwargs)))

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if is_concrete(args, kwargs):
            with checks_without_callbacks():
                return from_host(*args, **kwargs)
        return in_trace(*args, **kwargs)

    call.jitted = from_host
    return call
