"""How phadapt compiles its own programs: XLA options on CPU, programs that run once
compiled for one evaluation, and host-called programs traced without check callbacks.

The choice is explicit: a function made with ``jit(fn, one_shot=True)`` (or the
``.one_shot`` twin of one made with `jit`) compiles for one evaluation; nothing in the
calling thread changes how a program compiles.
"""

import dataclasses
import functools
import os
import threading

import equinox as eqx
import jax

from ._checks import is_concrete
from ._compat import at_top_level, equinox_checks_as_nan

# XLA:CPU's MLIR fusion emitters (its default) compile each of a closed loop's several
# hundred small fusions in a slower pipeline; the classic emitters compile the same
# programs faster and run the forward solves as fast or faster (a reverse pass through
# the solve ran slower: `xla_defaults`; benchmarks/README.md).
_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

# Programs that run once (a model's checks when it is built, the A.4 check) are compiled
# without LLVM's optimisation: their compile is their whole cost.
_ONE_SHOT_OPTIONS = {"xla_backend_optimization_level": 0}


def _accepted(options: dict) -> bool:
    """Whether the installed XLA compiles with `options` (it refuses unknown ones)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(0.0).compile()
    except Exception:  # noqa: BLE001 - any refusal means: compile with the defaults
        return False
    return True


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
    if "xla_cpu_use_fusion_emitters" in os.environ.get("XLA_FLAGS", ""):
        return {}
    if jax.default_backend() != "cpu" or not _accepted(_CPU_COMPILER_OPTIONS):
        return {}
    return dict(_CPU_COMPILER_OPTIONS)


@functools.cache
def one_shot_compiler_options() -> dict:
    """`compiler_options` plus, on CPU, LLVM at optimisation level 0, unless `XLA_FLAGS`
    names the level or the installed XLA refuses the option."""
    options = compiler_options()
    if jax.default_backend() != "cpu" or "xla_backend_optimization_level" in os.environ.get(
        "XLA_FLAGS", ""
    ):
        return options
    if not _accepted(options | _ONE_SHOT_OPTIONS):
        return options
    return options | _ONE_SHOT_OPTIONS


_NESTED, _TOP_LEVEL, _TOP_LEVEL_ONE_SHOT = 0, 1, 2
_OPTIONS = {
    _NESTED: None,
    _TOP_LEVEL: compiler_options,
    _TOP_LEVEL_ONE_SHOT: one_shot_compiler_options,
}


class _Jit:
    """`jit`'s function: ``jitter(fn, compiler_options=...)`` where it is called at the
    top level (phadapt's options, or those for one evaluation if `one_shot`), plain
    ``jitter(fn)`` inside another trace. Each is built at its first use
    (`compiler_options` must not run at import); attributes such as ``lower`` are those
    of the one the caller's context selects. `one_shot` gives the twin that compiles for
    one evaluation, sharing the built functions."""

    def __init__(self, fn, jitter, *, one_shot: bool = False, shared=None):
        self._fn = fn
        self._jitter = jitter
        self._one_shot = one_shot
        # kind -> jitted function; one build each (two would be two trace caches).
        self._built, self._lock = shared or ({}, threading.Lock())
        self._twin = None
        functools.update_wrapper(self, fn)

    @property
    def one_shot(self) -> "_Jit":
        """This function, compiled for one evaluation where called at the top level."""
        if self._one_shot:
            return self
        if self._twin is None:
            self._twin = _Jit(
                self._fn, self._jitter, one_shot=True, shared=(self._built, self._lock)
            )
        return self._twin

    def _selected(self):
        if not at_top_level():
            kind = _NESTED  # the enclosing program's options
        else:
            kind = _TOP_LEVEL_ONE_SHOT if self._one_shot else _TOP_LEVEL
        built = self._built.get(kind)
        if built is None:
            with self._lock:
                if kind not in self._built:
                    options = _OPTIONS[kind]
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


def jit(fn, *, arrays_only: bool = False, xla_defaults: bool = False, one_shot: bool = False):
    """``eqx.filter_jit(fn)`` (``jax.jit(fn)`` with `arrays_only`, for functions of
    arrays alone), compiled with phadapt's `compiler_options` when it is called outside
    any other trace (for one evaluation with `one_shot`: for checks, whose compile is
    their whole cost; never with `xla_defaults`: for programs that run slower with
    them, such as a reverse pass through the solve)."""
    import equinox as eqx

    jitter = jax.jit if arrays_only else eqx.filter_jit
    if xla_defaults:
        return jitter(fn)
    jitted = _Jit(fn, jitter)
    return jitted.one_shot if one_shot else jitted


def one_shot_functions(module):
    """A shallow copy of the equinox module `module` whose phadapt-compiled functions
    (the `jit` functions among its fields and theirs, as a robot model's ``M``, ``V`` and
    fast paths) compile
    for one evaluation where they are called at the top level: for checks that call
    them once."""
    view = object.__new__(type(module))
    for field in dataclasses.fields(module):
        value = getattr(module, field.name)
        if isinstance(value, _Jit):
            value = value.one_shot
        elif isinstance(value, eqx.Module):  # e.g. a system's fast paths
            value = one_shot_functions(value)
        object.__setattr__(view, field.name, value)
    return view


def _user_chose_on_error() -> bool:
    return "EQX_ON_ERROR" in os.environ


def checks_without_callbacks():
    """A context in which equinox's runtime checks (``eqx.error_if``) trace in its
    ``"nan"`` mode.

    For calls whose inputs were checked on the host already: diffrax checks ``t0``,
    ``t1``, ``dt0`` and the save times with ``error_if``, which under jit is a host
    callback, and JAX's persistent compilation cache never stores a program holding one,
    so every invocation of a command would compile its solves again. In ``"nan"`` mode a
    check that fails makes its value NaN (the member is then flagged as failed) instead of
    raising. Left alone where the user set ``EQX_ON_ERROR`` themselves.
    """
    import contextlib

    if _user_chose_on_error():
        return contextlib.nullcontext()
    return equinox_checks_as_nan()


def host_checked_jit(fn=None, *, xla_defaults: bool = False):
    """`jit` of `fn`, traced under `checks_without_callbacks` when every array argument
    is concrete (called from the host, inputs validated there); inside another trace the
    checks keep the user's mode. `xla_defaults` as in `jit`. The result's ``one_shot``
    is the same, compiled for one evaluation."""
    if fn is None:
        return functools.partial(host_checked_jit, xla_defaults=xla_defaults)
    # Two compiled twins: their traces are cached, so one mode must not leak into the other.
    # (equinox caches per function object, hence the second, distinct wrapper).
    from_host = jit(fn, xla_defaults=xla_defaults)
    in_trace = jit(
        functools.wraps(fn)(lambda *args, **kwargs: fn(*args, **kwargs)), xla_defaults=True
    )

    def checked(jitted):
        @functools.wraps(fn)
        def call(*args, **kwargs):
            if is_concrete(args, kwargs):
                with checks_without_callbacks():
                    return jitted(*args, **kwargs)
            return in_trace(*args, **kwargs)

        return call

    call = checked(from_host)
    call.jitted = from_host
    call.one_shot = checked(from_host.one_shot) if isinstance(from_host, _Jit) else call
    return call
