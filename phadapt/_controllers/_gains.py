"""Controller gains Kp, Kd, Ka as a differentiable pytree."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_concrete
from .._custom_types import Array, Float


class Gains(eqx.Module):
    """Gains of the tracking law (30) and the adaptation law (34).

    All three must be finite, symmetric and positive definite (concrete values are
    checked: a non-symmetric gain raises `ValueError`, since the certificates (38), (45)
    assume symmetric gains). They are ordinary array fields, so new gains never recompile
    and gradients flow through them. ``Gains.diagonal(kp, kd, ka)`` builds them from their
    diagonals, as in the paper.

    **Arguments:**

    - `kp`: ``Kp`` (k x k, or its diagonal), the stiffness of the error potential
      ``1/2 qbar^T Kp qbar``, eq. (20).
    - `kd`: ``Kd`` (k x k, or its diagonal), the damping injection ``ubar = -Kd ybar``.
    - `ka`: ``Ka`` (m x m, or its diagonal), the adaptation gain of eq. (34).

    **Raises:** `ValueError` if a gain is not numbers, not square, not finite, not
    symmetric or not positive definite, or if `kp` and `kd` differ in shape.
    """

    kp: Float[Array, "k k"]
    kd: Float[Array, "k k"]
    ka: Float[Array, "m m"]

    def __init__(self, kp, kd, ka):
        dtype = jnp.result_type(float)
        self.kp, self.kd, self.ka = (
            _as_matrix(name, g, dtype) for name, g in (("kp", kp), ("kd", kd), ("ka", ka))
        )
        for name, g in (("kp", self.kp), ("kd", self.kd), ("ka", self.ka)):
            if g.ndim != 2 or g.shape[0] != g.shape[1]:
                raise ValueError(f"Gain `{name}` must be square, got shape {g.shape}.")
            if not isinstance(g, jnp.ndarray) or not is_concrete(g):
                continue
            _check_concrete(name, np.asarray(g))
        if self.kp.shape != self.kd.shape:
            raise ValueError(f"`kp` {self.kp.shape} and `kd` {self.kd.shape} differ in shape.")

    @classmethod
    def diagonal(cls, kp, kd, ka) -> "Gains":
        """Gains from their diagonals, as in the paper (``Kp = diag(20, 20)``...).

        **Arguments:**

        - `kp`, `kd`, `ka`: the diagonals (a scalar or a 1-D array each).

        **Returns:** a `Gains`.

        **Raises:** `ValueError` for a diagonal that is a matrix (pass matrices to
        ``Gains(kp, kd, ka)``) and as `Gains`.
        """

        for name, g in (("kp", kp), ("kd", kd), ("ka", ka)):
            if np.ndim(g) > 1:
                raise ValueError(
                    f"`{name}` must be a diagonal (a scalar or a 1-D array), got shape "
                    f"{np.shape(g)}; pass full matrices to Gains(kp, kd, ka)."
                )

        def matrix(name, g):
            if is_concrete(g):  # on the host: no program compiled for a diagonal
                try:
                    return np.diag(np.atleast_1d(np.asarray(g, float)))
                except (TypeError, ValueError):
                    raise ValueError(f"`{name}` must be numbers, got {g!r}.") from None
            return jnp.diag(jnp.atleast_1d(jnp.asarray(g, float)))

        return cls(*(matrix(name, g) for name, g in (("kp", kp), ("kd", kd), ("ka", ka))))

    def diagonals(self) -> dict[str, list[float]]:
        """``{"kp": [...], "kd": [...], "ka": [...]}`` (for JSON)."""
        return {n: np.diag(np.asarray(getattr(self, n))).tolist() for n in ("kp", "kd", "ka")}


def _check_concrete(name: str, g: np.ndarray) -> None:
    """Refuse a gain that is not finite, symmetric and positive definite: the
    certificates (38) and (45) hold only for symmetric gains."""
    if not g.size:
        return
    if not np.all(np.isfinite(g)):
        raise ValueError(f"Gain `{name}` must be finite, got {g.tolist()}.")
    scale = float(np.max(np.abs(g)))
    if float(np.max(np.abs(g - g.T))) > 100 * np.finfo(g.dtype).eps * scale:
        raise ValueError(
            f"Gain `{name}` must be symmetric (the energy balance (38) and the bound (45) "
            f"assume it), got {g.tolist()}; use 0.5 * (K + K.T) if that is what you mean."
        )
    if not np.all(np.linalg.eigvalsh(g) > 0):
        raise ValueError(f"Gain `{name}` must be positive definite, got {g.tolist()}.")


def _as_matrix(name, g, dtype):
    g = as_numbers(g, dtype, message=f"Gain `{name}` must be numbers, got {g!r}.", xp=jnp)
    return jnp.diag(g) if g.ndim == 1 else g
