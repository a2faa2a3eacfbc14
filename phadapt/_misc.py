"""Small helpers shared by every layer."""

import collections
import contextlib
import functools
import os
import threading

import jax
import numpy as np

#: Sub-jaxpr parameters of call-like primitives (walkers of a jaxpr follow them inline).
CALL_JAXPR_PARAM = {
    "pjit": "jaxpr",
    "jit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "checkpoint": "jaxpr",
    "remat": "jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "custom_vjp_call_jaxpr": "fun_jaxpr",
}


def is_integer(value) -> bool:
    """A Python or NumPy integer (or a 0-d integer array): not a bool, a float or a
    string. For host values, never tracers."""
    return np.ndim(value) == 0 and np.issubdtype(np.asarray(value).dtype, np.integer)


def as_numbers(value, dtype=float, *, message: str, xp=np):
    """``xp.asarray(value, dtype)``, or `ValueError(message)` for what is not numbers (a
    string, a ragged list) instead of NumPy's or JAX's own message."""
    try:
        return xp.asarray(value, dtype)
    except (TypeError, ValueError):
        raise ValueError(message) from None


def is_concrete(*xs) -> bool:
    """Whether no leaf of `xs` is a tracer (so its values can be checked eagerly)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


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


# XLA:CPU's MLIR fusion emitters (its default) compile each of a closed loop's several
# hundred small fusions in a slower pipeline; the classic emitters compile the same
# programs faster and run the forward solves as fast or faster (a reverse pass through
# the solve ran slower: `xla_defaults`; benchmarks/README.md).
_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def compiler_options() -> dict:
    """The XLA compile options of phadapt's own programs (``jax.jit(...,
    compiler_options=...)``; the user's programs keep XLA's defaults).

    On CPU, XLA's classic kernel emitters instead of its MLIR fusion emitters. Empty off
    CPU, where the user chose ``xla_cpu_use_fusion_emitters`` in ``XLA_FLAGS`` themselves,
    and where the installed XLA does not take the option. Asks for the backend, so it is
    called at the first compile, never at import (``import phadapt`` configures the
    devices before the backend starts).
    """
    import os

    if "xla_cpu_use_fusion_emitters" in os.environ.get("XLA_FLAGS", ""):
        return {}
    if jax.default_backend() != "cpu":
        return {}
    try:  # an XLA without the option refuses it at compile time
        probe = jax.jit(lambda x: x + 1, compiler_options=_CPU_COMPILER_OPTIONS)
        probe.lower(0.0).compile()
    except Exception:  # noqa: BLE001 - any refusal means: compile with the defaults
        return {}
    return dict(_CPU_COMPILER_OPTIONS)


# Programs that run once (a model's checks when it is built, the A.4 check) are compiled
# without LLVM's optimisation: their compile is their whole cost.
_ONE_SHOT_OPTIONS = {"xla_backend_optimization_level": 0}
_one_shot = threading.local()


@contextlib.contextmanager
def thread_setting(state: threading.local, name: str, value):
    """Within this context, ``state.name`` is `value` in this thread (restored after, or
    unset again if it was unset)."""
    unset = object()
    before = getattr(state, name, unset)
    setattr(state, name, value)
    try:
        yield
    finally:
        if before is unset:
            delattr(state, name)
        else:
            setattr(state, name, before)


def one_shot_compiles():
    """Within this context, this thread's calls of phadapt's `jit` functions compile for
    one evaluation (`one_shot_compiler_options`): for checks, whose compile is their whole
    cost. The programs are cached apart from the optimised ones."""
    return thread_setting(_one_shot, "active", True)


def in_one_shot_compiles() -> bool:
    """Whether this thread is within `one_shot_compiles`."""
    return getattr(_one_shot, "active", False)


def in_one_shot(fn):
    """`fn` running under `one_shot_compiles` in whichever thread calls it (a worker
    thread does not inherit the caller's)."""

    @functools.wraps(fn)
    def call(*args, **kwargs):
        with one_shot_compiles():
            return fn(*args, **kwargs)

    return call


@functools.cache
def one_shot_compiler_options() -> dict:
    """`compiler_options` plus, on CPU, LLVM at optimisation level 0, unless `XLA_FLAGS`
    names the level or the installed XLA refuses the option."""
    options = compiler_options()
    if jax.default_backend() != "cpu" or "xla_backend_optimization_level" in os.environ.get(
        "XLA_FLAGS", ""
    ):
        return options
    try:
        probe = jax.jit(lambda x: x + 1, compiler_options=options | _ONE_SHOT_OPTIONS)
        probe.lower(0.0).compile()
    except Exception:  # noqa: BLE001 - any refusal means: the usual options
        return options
    return options | _ONE_SHOT_OPTIONS


try:  # JAX takes compile options only on a top-level jit, and has no public test for it
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # an older or newer JAX: treated as nested, compiled with the defaults
    _trace_state_clean = None


def _at_top_level() -> bool:
    """Whether no JAX trace is active in this thread."""
    return _trace_state_clean is not None and _trace_state_clean()


class _Jit:
    """`jit`'s function: ``jitter(fn, compiler_options=compiler_options())`` where it is
    called at the top level, plain ``jitter(fn)`` inside another trace. Each is built at
    its first use (`compiler_options` must not run at import); attributes such as
    ``lower`` are those of the one the caller's context selects."""

    def __init__(self, fn, jitter):
        self._fn = fn
        self._jitter = jitter
        self._built = {}  # 0 nested, 1 top level, 2 top level one-shot -> jitted function
        self._lock = threading.Lock()
        functools.update_wrapper(self, fn)

    def _selected(self):
        top_level = _at_top_level()
        # Nested: the enclosing program's options; at the top level, phadapt's (for one
        # evaluation under `one_shot_compiles`).
        kind = 0 if not top_level else 2 if in_one_shot_compiles() else 1
        built = self._built.get(kind)
        if built is None:
            with self._lock:  # one build each: two would be two trace caches, two compiles
                if kind not in self._built:
                    options = (None, compiler_options, one_shot_compiler_options)[kind]
                    self._built[kind] = self._jitter(
                        self._fn, compiler_options=(options and options()) or None
                    )
            built = self._built[kind]
        return built

    def __call__(self, *args, **kwargs):
        return self._selected()(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._selected(), name)

    def __repr__(self):
        return f"<phadapt jit of {self._fn!r}>"


def jit(fn, *, arrays_only: bool = False, xla_defaults: bool = False):
    """``eqx.filter_jit(fn)`` (``jax.jit(fn)`` with `arrays_only`, for functions of
    arrays alone), compiled with phadapt's `compiler_options` when it is called outside
    any other trace (never with `xla_defaults`: for programs that run slower with them,
    such as a reverse pass through the solve)."""
    import equinox as eqx

    jitter = jax.jit if arrays_only else eqx.filter_jit
    if xla_defaults:
        return jitter(fn)
    return _Jit(fn, jitter)


def host_checked_jit(fn=None, *, xla_defaults: bool = False):
    """`jit` of `fn`, traced under `checks_without_callbacks` when every array argument
    is concrete (called from the host, inputs validated there); inside another trace the
    checks keep the user's mode. `xla_defaults` as in `jit`."""
    if fn is None:
        return functools.partial(host_checked_jit, xla_defaults=xla_defaults)
    # Two compiled twins: their traces are cached, so one mode must not leak into the other.
    # (equinox caches per function object, hence the second, distinct wrapper).
    from_host = jit(fn, xla_defaults=xla_defaults)
    in_trace = jit(
        functools.wraps(fn)(lambda *args, **kwargs: fn(*args, **kwargs)), xla_defaults=True
    )

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if is_concrete(args, kwargs):
            with checks_without_callbacks():
                return from_host(*args, **kwargs)
        return in_trace(*args, **kwargs)

    call.jitted = from_host
    return call
