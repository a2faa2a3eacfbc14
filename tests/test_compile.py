"""phadapt's compiled programs: compile options only at the top level, one-shot twins for
programs run a few times, and equinox checks without host callbacks (so programs can be
cached), in any thread."""

import os

import numpy as np
import pytest


def test_jit_takes_compile_options_only_at_the_top_level(monkeypatch):
    """phadapt's own programs compile with `compiler_options` when called outside any
    trace, and without them inside one (JAX refuses options on a nested jit, even where
    every argument is concrete); the user's choice in ``XLA_FLAGS`` wins."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from phadapt import _compile

    expected = {"xla_cpu_use_fusion_emitters": False} if jax.default_backend() == "cpu" else {}
    assert _compile.compiler_options() == expected
    built = []
    filter_jit = eqx.filter_jit
    monkeypatch.setattr(
        eqx, "filter_jit", lambda fn, **kwargs: built.append(kwargs) or filter_jit(fn, **kwargs)
    )
    f = _compile.jit(lambda x: jnp.sin(x) + x)
    assert float(f(jnp.array(1.0))) == pytest.approx(np.sin(1.0) + 1.0, rel=1e-15)
    nested = jax.jit(lambda: f(jnp.array(1.0)))  # concrete argument, inside a trace
    assert float(nested()) == pytest.approx(np.sin(1.0) + 1.0, rel=1e-15)
    assert float(f(jnp.array(2.0))) == pytest.approx(np.sin(2.0) + 2.0, rel=1e-15)
    assert built == [{"compiler_options": expected or None}, {"compiler_options": None}]
    _compile.jit(lambda x: x, xla_defaults=True)  # e.g. the gradient: no options anywhere
    assert built[2:] == [{}]
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert _compile.compiler_options.__wrapped__() == {}


def test_one_shot_compiles_only_where_asked(monkeypatch):
    """A `jit` function's ``one_shot`` twin (a model's checks, the A.4 check) compiles
    without LLVM's optimisation, cached apart from the optimised program, in any thread
    that calls it; the function itself, in any thread, stays optimised; the numbers are
    the same."""
    import concurrent.futures

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from phadapt import _compile

    if jax.default_backend() != "cpu":
        pytest.skip("the one-shot option is XLA:CPU's")
    usual = _compile.compiler_options()
    assert _compile.one_shot_compiler_options() == usual | {"xla_backend_optimization_level": 0}
    built = []
    filter_jit = eqx.filter_jit
    monkeypatch.setattr(
        eqx, "filter_jit", lambda fn, **kwargs: built.append(kwargs) or filter_jit(fn, **kwargs)
    )
    f = _compile.jit(lambda x: jnp.sin(x) * x)
    once = float(f.one_shot(jnp.array(0.7)))
    with concurrent.futures.ThreadPoolExecutor(1) as pool:  # another thread: not asked
        other = pool.submit(f, jnp.array(0.7)).result()
    # The same arithmetic, optimised or not (to rounding: LLVM may contract differently).
    assert float(f(jnp.array(0.7))) == pytest.approx(once, rel=1e-14)
    assert float(other) == pytest.approx(once, rel=1e-14)
    options = [b["compiler_options"] for b in built]
    assert options == [_compile.one_shot_compiler_options(), usual or None]
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        assert float(pool.submit(f.one_shot, jnp.array(0.7)).result()) == once
    assert len(built) == 2  # the one-shot program was reused
    assert f.one_shot is f.one_shot.one_shot
    g = _compile.jit(lambda x: jnp.cos(x), one_shot=True)
    assert float(g(jnp.array(0.7))) == pytest.approx(np.cos(0.7), rel=1e-15)
    assert built[2:] == [{"compiler_options": _compile.one_shot_compiler_options()}]
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=2")
    assert _compile.one_shot_compiler_options.__wrapped__() == usual


def test_host_checked_jit_keeps_checks_without_host_callbacks():
    """Called from the host, an equinox check compiles to a NaN (no host callback, so the
    program can be cached); inside the user's own trace it still raises."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from phadapt._compile import host_checked_jit

    checked = host_checked_jit(lambda x: eqx.error_if(x, x > 0, "x must not be positive"))
    assert float(checked(jnp.array(-1.0))) == -1.0
    assert np.isnan(float(checked(jnp.array(1.0))))
    text = checked.jitted.lower(jnp.array(1.0)).as_text()
    assert "callback" not in text
    with pytest.raises(Exception, match="x must not be positive"):
        jax.block_until_ready(jax.jit(checked)(jnp.array(1.0)))
    # The NaN mode does not leak into checks traced elsewhere with the same shapes.
    plain = eqx.filter_jit(lambda x: eqx.error_if(x, x > 0, "still raises"))
    with pytest.raises(Exception, match="still raises"):
        jax.block_until_ready(plain(jnp.array(1.0)))


def test_nan_mode_checks_are_counted_across_threads():
    """`checks_without_callbacks` entered in two threads at once: both trace in "nan"
    mode until the last leaves, which restores equinox's own function."""
    import threading

    import equinox._errors as errors

    from phadapt._compile import checks_without_callbacks

    original = errors.branched_error_if_impl_jit
    inside, release = threading.Barrier(2), threading.Event()
    seen = []

    def worker():
        with checks_without_callbacks():
            inside.wait()
            release.wait()
            seen.append(errors.branched_error_if_impl_jit is not original)

    thread = threading.Thread(target=worker)
    thread.start()
    with checks_without_callbacks():
        inside.wait()
        release.set()
        thread.join()  # the worker left first: still patched for this thread
        seen.append(errors.branched_error_if_impl_jit is not original)
    assert seen == [True, True] or os.environ.get("EQX_ON_ERROR")
    assert errors.branched_error_if_impl_jit is original
