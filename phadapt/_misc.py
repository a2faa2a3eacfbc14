"""Small helpers shared by every layer."""

import jax


def is_concrete(*xs) -> bool:
    """Whether no leaf of `xs` is a tracer (so its values can be checked eagerly)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))
