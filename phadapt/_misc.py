"""Small helpers shared by every layer."""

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
