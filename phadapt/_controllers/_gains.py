"""Controller gains Kp, Kd, Ka as a differentiable pytree."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, Float
from .._misc import is_concrete


class Gains(eqx.Module):
    """Gains of the tracking law (30) and the adaptation law (34).

    All three must be symmetric positive definite. They are ordinary array fields, so
    new gains never recompile and gradients flow through them. ``Gains.diagonal(kp, kd,
    ka)`` builds them from their diagonals, as in the paper.

    **Arguments:**

    - `kp`: ``Kp`` (k x k, or its diagonal), the stiffness of the error potential
      ``1/2 qbar^T Kp qbar``, eq. (20).
    - `kd`: ``Kd`` (k x k, or its diagonal), the damping injection ``ubar = -Kd ybar``.
    - `ka`: ``Ka`` (m x m, or its diagonal), the adaptation gain of eq. (34).

    **Raises:** `ValueError` if `kp` and `kd` differ in shape.
    """

    kp: Float[Array, "k k"]
    kd: Float[Array, "k k"]
    ka: Float[Array, "m m"]

    def __init__(self, kp, kd, ka):
        dtype = jnp.result_type(float)
        self.kp, self.kd, self.ka = (_as_matrix(g, dtype) for g in (kp, kd, ka))
        for name, g in (("kp", self.kp), ("kd", self.kd), ("ka", self.ka)):
            if g.ndim != 2 or g.shape[0] != g.shape[1]:
                raise ValueError(f"Gain `{name}` must be square, got shape {g.shape}.")
            if not isinstance(g, jnp.ndarray) or not is_concrete(g):
                continue
            if g.size and not np.all(np.linalg.eigvalsh(0.5 * (g + g.T)) > 0):
                raise ValueError(
                    f"Gain `{name}` must be positive definite, got {np.asarray(g)}."
                )
        if self.kp.shape != self.kd.shape:
            raise ValueError(f"`kp` {self.kp.shape} and `kd` {self.kd.shape} differ in shape.")

    @classmethod
    def diagonal(cls, kp, kd, ka) -> "Gains":
        """Gains from their diagonals, as in the paper (``Kp = diag(20, 20)``...)."""
        return cls(*(jnp.diag(jnp.atleast_1d(jnp.asarray(g, float))) for g in (kp, kd, ka)))

    def diagonals(self) -> dict[str, list[float]]:
        """``{"kp": [...], "kd": [...], "ka": [...]}`` (for JSON)."""
        return {n: np.diag(np.asarray(getattr(self, n))).tolist() for n in ("kp", "kd", "ka")}


def _as_matrix(g, dtype):
    g = jnp.asarray(g, dtype)
    return jnp.diag(g) if g.ndim == 1 else g
