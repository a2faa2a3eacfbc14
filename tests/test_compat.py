"""The private JAX and equinox names phadapt/_compat.py relies on still exist: a new
release that removes one fails here, loudly, instead of making phadapt silently slower
(compile options dropped, checks back to host callbacks, devices left at one)."""

import importlib

import pytest

from phadapt import _compat


@pytest.mark.parametrize(("module", "name"), _compat.PRIVATE_NAMES)
def test_private_name_exists(module, name):
    assert hasattr(importlib.import_module(module), name), (
        f"{module}.{name} is gone: update phadapt/_compat.py for this JAX/equinox release"
    )


def test_top_level_and_backend_are_seen():
    import jax
    import jax.numpy as jnp

    assert _compat.at_top_level()
    inside = []
    jax.make_jaxpr(lambda x: inside.append(_compat.at_top_level()) or x)(jnp.zeros(()))
    assert inside == [False]
    jnp.zeros(()).block_until_ready()
    assert _compat.backend_started()


def test_equinox_checks_as_nan_swaps_and_restores():
    import equinox._errors as errors

    original = errors.branched_error_if_impl_jit
    with _compat.equinox_checks_as_nan():
        assert errors.branched_error_if_impl_jit is not original
    assert errors.branched_error_if_impl_jit is original
