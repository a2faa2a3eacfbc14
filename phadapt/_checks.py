"""Input checks shared by every layer: integers, numbers, concrete values, float64,
memory."""

import os

import jax
import numpy as np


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


def refuse_beyond_memory(needed: float, what: str, advice: str) -> None:
    """Refuse, with `ValueError`, `needed` bytes beyond this machine's physical memory:
    "`what` need about ... GB and this machine has ... GB: `advice`" (no check off
    POSIX)."""
    try:
        available = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    if needed > available:
        raise ValueError(
            f"{what} need about {needed / 1e9:.3g} GB and this machine has "
            f"{available / 1e9:.3g} GB: {advice}."
        )
