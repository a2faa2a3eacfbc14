"""Robust modifications of the adaptation laws (34) and Slotine-Li's ``zhat' = -Gamma Y^T s``.

Each is a small module held by an adaptive law as its `adaptation` field
(``AdaptivePH(system, trajectory, gains, adaptation=Projection(lower, upper))``). It maps
the unmodified update ``tau`` (``-Ka Delta^T ybar`` for (34), ``-Ka Y^T s`` for
Slotine-Li) to the rate the law uses, and, for the discrete (sampled) law, the Euler step
``zhat_{k+1}`` to the value kept (`project`). Textbook forms (Ioannou and Sun, *Robust
Adaptive Control*, Sec. 4.6, 8.5; Ioannou and Kokotovic 1984), see METHOD.md.

`balance` says what becomes of the certificate (38):

- ``"exact"`` (`PlainAdaptation`): ``dH/dt = -ybar^T (D + Kd) ybar`` exactly.
- ``"inequality"`` (`Projection`): ``dH/dt <= -ybar^T (D + Kd) ybar``; the residual
  ``dH/dt + dissipation`` is ``<= 0``, the bound (45) still holds.
- ``"none"`` (`SigmaModification`, `DeadZone`): extra terms (``-sigma zbar^T (zhat -
  z0)``; ``zbar^T Ka^{-1} tau`` while frozen) that need the unknown ``z``; boundedness
  survives (the point of them), the bound (45) is not claimed.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._checks import as_numbers, is_concrete
from .._custom_types import Matrix, ParamVector, Vector


def _as_number(value) -> float:
    """`value` as a float; NaN (refused by the caller) for what is not one number."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _as_prior(prior):
    """A prior as a float array (a list would fail inside the traced law), or None."""
    if prior is None:
        return None
    message = f"`prior` must be numbers, got {prior!r}."
    return as_numbers(prior, jnp.result_type(float), message=message, xp=jnp)


class AbstractAdaptation(eqx.Module):
    """How an adaptive law turns its raw update ``tau`` into ``zhat'``: the base of the
    robust modifications of the adaptation law (34) (and of Slotine-Li's
    ``zhat' = -Gamma Y^T s``), passed as ``adaptation=`` to `AdaptivePH` or `SlotineLi`.

    A subclass implements `rate` (``zhat'`` from ``tau = -Ka Delta^T ybar``, or
    ``-Ka Y^T s``), may override `project` (the estimate kept after a discrete step of a
    sampled `Deployment`), and sets the class attribute `balance`, what remains of the
    certificate (38): ``"exact"``, ``"inequality"`` (``dH/dt <= -ybar^T (D + Kd) ybar``,
    the bound (45) holds) or ``"none"``. It reaches the solution as
    `ClosedLoopSolution.balance`. One that holds per-parameter values overrides
    `check_fits`, which the law calls when it is built.
    """

    balance: eqx.AbstractClassVar[str]

    def check_fits(self, num_parameters: int, ka: Matrix) -> None:
        """Raise `ValueError` if this adaptation does not fit a law with `num_parameters`
        uncertain parameters and adaptation gain `ka`; nothing to check by default."""

    @abc.abstractmethod
    def rate(
        self,
        tau: ParamVector,
        zhat: ParamVector,
        nominal: ParamVector,
        ka: Matrix,
        error: Vector,
    ) -> ParamVector:
        """``zhat'`` from the raw update `tau`, the estimate error `zhat`, the nominal
        values, the gain `ka` and the adaptation error (``ybar``, or ``s`` for Slotine-Li)."""

    def project(self, zhat: ParamVector, nominal: ParamVector) -> ParamVector:
        """The estimate kept after a discrete step (identity unless bounded)."""
        return zhat


class PlainAdaptation(AbstractAdaptation):
    """The law as written: ``zhat' = tau``, i.e. (34) ``zhat' = -Ka Delta^T ybar`` itself
    (the default of `AdaptivePH` and `SlotineLi`). The balance (38) holds exactly
    (``balance = "exact"``) and with it the bound (45). No arguments.
    """

    balance: ClassVar[str] = "exact"

    def rate(self, tau, zhat, nominal, ka, error):
        return tau


class Projection(AbstractAdaptation):
    """Discontinuous projection of the adaptation law (34) onto the box
    ``lower <= nominal + zhat <= upper`` of the estimated parameters ``theta_hat``
    (Ioannou and Sun, *Robust Adaptive Control*, Sec. 4.6 and 8.5; METHOD.md).

    A component of ``tau`` is zeroed where the estimate is on (or past) a face and the
    update points outward; for a diagonal ``Ka`` (checked when concrete) this is the
    projection of METHOD.md, so ``zbar^T Ka^{-1} (zhat' - tau) <= 0`` whenever the real
    parameters lie in the box: ``dH/dt <= -ybar^T (D + Kd) ybar``. The discrete law clips
    after its Euler step (`project`), so its estimates never leave the box; the
    continuous one leaves it at most by the solver's error at a face.

    Use `Projection.relative` for ``[low, high] x nominal`` (a zero nominal, e.g.
    friction, gets ``[0, inf)``). The bounds are array fields (new ones do not
    recompile).

    ``balance = "inequality"``: ``dH/dt + dissipation <= 0`` and the bound (45) still
    hold, provided the real parameters lie in the box.

    **Arguments:**

    - `lower`: the lower bound of each estimated parameter ``theta_hat_i`` (1-D, one value
      per uncertain parameter, in the parameter's unit; ``-inf`` for none).
    - `upper`: the upper bounds, same shape (``inf`` for none).

    **Raises:** `ValueError` if `lower` and `upper` are not 1-D of the same shape, hold
    NaN, or if ``lower > upper`` somewhere. When the law is built (or at use, if its gains were
    traced then), `ValueError` if the law's ``Ka`` is not diagonal.
    """

    lower: ParamVector
    upper: ParamVector
    balance: ClassVar[str] = "inequality"

    def __init__(self, lower, upper):
        dtype = jnp.result_type(float)
        self.lower = jnp.asarray(lower, dtype)
        self.upper = jnp.asarray(upper, dtype)

    def __check_init__(self):
        if self.lower.ndim != 1 or self.lower.shape != self.upper.shape:
            raise ValueError(
                "`lower` and `upper` must be 1-D, one value per uncertain parameter, "
                f"got shapes {self.lower.shape} and {self.upper.shape}."
            )
        if is_concrete(self.lower, self.upper):
            lower, upper = np.asarray(self.lower), np.asarray(self.upper)
            if np.isnan(lower).any() or np.isnan(upper).any():
                raise ValueError(f"Projection bounds must not be NaN, got {lower}, {upper}.")
            if not np.all(lower <= upper):
                raise ValueError(f"Projection needs lower <= upper, got {lower}, {upper}.")

    @classmethod
    def relative(cls, nominal, low: float = 0.1, high: float = 10.0) -> "Projection":
        """The box ``[low, high] x nominal`` per parameter; ``[0, inf)`` where nominal is 0.

        **Arguments:**

        - `nominal`: the nominal parameter values (e.g. ``system.nominal``).
        - `low`, `high`: the relative bounds, ``0 < low <= 1 <= high`` (default 0.1 and
          10); a negative nominal gets ``[high, low] x nominal``.

        **Returns:** a `Projection`.

        **Raises:** `ValueError` unless ``0 < low <= 1 <= high``.
        """
        nominal = np.asarray(nominal, float)
        if not 0 < low <= 1 <= high:
            raise ValueError(f"Need 0 < low <= 1 <= high, got low={low}, high={high}.")
        a, b = low * nominal, high * nominal
        zero = nominal == 0
        return cls(
            np.where(zero, 0.0, np.minimum(a, b)), np.where(zero, np.inf, np.maximum(a, b))
        )

    def rate(self, tau, zhat, nominal, ka, error):
        if is_concrete(ka) and not bool(jnp.all(ka == jnp.diag(jnp.diag(ka)))):
            raise ValueError("Projection onto a box needs a diagonal `ka`.")
        theta = nominal + zhat
        outward = ((theta >= self.upper) & (tau > 0)) | ((theta <= self.lower) & (tau < 0))
        return jnp.where(outward, 0.0, tau)

    def project(self, zhat, nominal):
        return jnp.clip(nominal + zhat, self.lower, self.upper) - nominal

    def check_fits(self, num_parameters, ka):
        if self.lower.shape != (num_parameters,):
            raise ValueError(
                f"The projection bounds need {num_parameters} values (one per "
                f"uncertain parameter), got {self.lower.shape}."
            )
        if is_concrete(ka):
            ka = np.asarray(ka)  # on the host: no program compiled for a check
            if np.any(ka != np.diag(np.diag(ka))):
                raise ValueError(
                    "Projection onto a box needs a diagonal `ka` (the adaptation gain); "
                    f"got {ka.tolist()}."
                )


class SigmaModification(AbstractAdaptation):
    """Sigma-modification of the adaptation law (34) (Ioannou and Kokotovic 1984;
    METHOD.md)::

        zhat' = tau - sigma Ka (zhat - z0) = -Ka (Delta^T ybar + sigma (zhat - z0))

    with ``z0`` the prior estimate error (default 0: trust the nominal model). Bounded
    estimates under a bounded disturbance (no parameter drift), at the price of a bias
    towards ``z0``. The balance (38) gains ``-sigma zbar^T (zhat - z0)``, which needs the
    unknown ``z``: ``balance = "none"``, the bound (45) is not claimed.

    **Fields:**

    - `sigma`: the leakage ``sigma >= 0`` (``sigma Ka`` is a rate [1/s]; 0: the plain
      law).
    - `prior`: ``z0``, one value per uncertain parameter (default ``None``: zeros, the
      nominal values).

    **Raises:** `ValueError` if a concrete `sigma` is negative or not finite, or a
    concrete `prior` is not a finite vector; when the law is built, if `prior` is not one
    value per uncertain parameter.
    """

    sigma: float
    prior: ParamVector | None = eqx.field(default=None, converter=_as_prior)
    balance: ClassVar[str] = "none"

    def __check_init__(self):
        if is_concrete(self.sigma) and not 0 <= _as_number(self.sigma) < np.inf:
            raise ValueError(f"`sigma` must be finite and >= 0, got {self.sigma!r}.")
        if self.prior is not None and is_concrete(self.prior):
            prior = np.asarray(self.prior, float)
            if prior.ndim != 1 or not np.all(np.isfinite(prior)):
                raise ValueError(
                    f"`prior` must be a finite vector, one value per uncertain parameter, "
                    f"got {prior}."
                )

    def check_fits(self, num_parameters, ka):
        if self.prior is not None and np.shape(self.prior) != (num_parameters,):
            raise ValueError(
                f"The sigma-modification `prior` needs {num_parameters} values (one "
                f"per uncertain parameter), got shape {np.shape(self.prior)}."
            )

    def rate(self, tau, zhat, nominal, ka, error):
        prior = jnp.zeros_like(zhat) if self.prior is None else self.prior
        return tau - self.sigma * (ka @ (zhat - prior))


class DeadZone(AbstractAdaptation):
    """Dead zone on the adaptation law (34) (METHOD.md): ``zhat' = tau`` while
    ``||ybar|| > width`` (``||s||`` for `SlotineLi`), else 0, so that small errors
    (noise) do not make the estimates drift. While frozen the balance (38) gains
    ``zbar^T Ka^{-1} tau``, which needs the unknown ``z``: ``balance = "none"``, the
    bound (45) is not claimed.

    **Fields:**

    - `width`: the dead-zone radius ``delta >= 0`` in the units of ``ybar`` [rad/s] (or
      of ``s``); pick it above the noise level of the error.

    **Raises:** `ValueError` if a concrete `width` is negative or not finite.
    """

    width: float
    balance: ClassVar[str] = "none"

    def __check_init__(self):
        if is_concrete(self.width) and not 0 <= _as_number(self.width) < np.inf:
            raise ValueError(f"`width` must be finite and >= 0, got {self.width!r}.")

    def rate(self, tau, zhat, nominal, ka, error):
        return jnp.where(error @ error > self.width**2, tau, 0.0)
