"""What `tune` optimizes: unconstrained parameters that always map to positive definite
gains. `PositiveGains` holds the raw gains themselves; `NaturalFrequencyGains` holds what
a control engineer reads (per-joint natural frequency and damping ratio, an adaptation
gain per kind of parameter)."""

import math
import re

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from .._controllers import Gains
from .._custom_types import Array


class AbstractGainParameters(eqx.Module):
    """Unconstrained parameters of positive definite gains. Every value of the array
    fields maps to valid gains (`to_gains`); the optimizer moves the array fields only."""

    def to_gains(self) -> Gains:
        raise NotImplementedError

    def describe(self) -> dict:
        """The tuned numbers by name, for ``tuning.json``."""
        raise NotImplementedError


class PositiveGains(AbstractGainParameters):
    """The raw gains, log-transformed.

    ``parameterization="log"``: diagonal gains ``K = diag(exp(raw))``.
    ``parameterization="cholesky"``: full gains ``K = L L^T`` with ``L`` lower triangular
    and ``diag(L) = exp(diag(raw))``, so every value of ``raw`` is a valid gain.
    ``PositiveGains.from_gains(gains, parameterization)`` and ``to_gains()`` convert.

    **Arguments:**

    - `kp_raw`, `kd_raw`, `ka_raw`: the raw parameters.
    - `parameterization`: ``"log"`` or ``"cholesky"``.

    **Raises:** `ValueError` for another `parameterization`.
    """

    kp_raw: Array
    kd_raw: Array
    ka_raw: Array
    parameterization: str = eqx.field(static=True)

    @classmethod
    def from_gains(cls, gains: Gains, parameterization: str = "log") -> "PositiveGains":
        if parameterization == "log":
            raws = (jnp.log(jnp.diag(g)) for g in (gains.kp, gains.kd, gains.ka))
        elif parameterization == "cholesky":
            raws = (_cholesky_raw(g) for g in (gains.kp, gains.kd, gains.ka))
        else:
            raise ValueError(
                f"`parameterization` must be 'log' or 'cholesky', got {parameterization!r}."
            )
        return cls(*raws, parameterization=parameterization)

    def to_gains(self) -> Gains:
        to = _from_log_diagonal if self.parameterization == "log" else _from_cholesky_raw
        return Gains(to(self.kp_raw), to(self.kd_raw), to(self.ka_raw))

    def describe(self) -> dict:
        return {"parameterization": self.parameterization} | diagonals(self)


class NaturalFrequencyGains(AbstractGainParameters):
    """Gains as a control engineer reads them: per joint ``j`` a natural frequency
    ``omega_j`` [rad/s] and a damping ratio ``zeta_j`` of the error dynamics linearized
    with the nominal inertia ``M_jj`` at the start of the desired motion, and one
    adaptation gain per kind of parameter (mass, first moment, inertia, friction, ...)::

        Kp_j = omega_j^2 M_jj,   Kd_j = 2 zeta_j omega_j M_jj,   Ka_i = a_{kind(i)} r_i

    ``r_i`` keeps the relative size of parameters of one kind as the start gains had it
    (their geometric mean is 1). The array fields hold ``log omega``, ``log zeta`` and
    ``log a``, so every value gives diagonal positive definite gains.

    Build it with `NaturalFrequencyGains.from_gains(gains, system, q)`.

    **Fields:** `log_omega`, `log_zeta` (per joint), `log_adaptation` (per kind);
    `inertia` (``M_jj``), `kinds` (the kind names), `kind_of` (each parameter's kind),
    `ratio` (``r_i``): static.
    """

    log_omega: Array
    log_zeta: Array
    log_adaptation: Array
    inertia: tuple[float, ...] = eqx.field(static=True)
    kinds: tuple[str, ...] = eqx.field(static=True)
    kind_of: tuple[int, ...] = eqx.field(static=True)
    ratio: tuple[float, ...] = eqx.field(static=True)

    @classmethod
    def from_gains(cls, gains: Gains, system, q) -> "NaturalFrequencyGains":
        """The frequencies, damping ratios and adaptation gains of `gains` (their
        diagonals), with ``M_jj`` the nominal inertia of `system` at configuration `q`
        (the desired motion's start).

        **Raises:** `ValueError` for gains that are not a `Gains` of this system's sizes.
        """
        if not isinstance(gains, Gains):
            raise ValueError(f"`gains` must be a phadapt.Gains, got {type(gains).__name__}.")
        names = system.parameter_names
        if gains.kp.shape[0] != system.dof or gains.ka.shape[0] != len(names):
            raise ValueError(
                f"The gains fit {gains.kp.shape[0]} joints and {gains.ka.shape[0]} "
                f"parameters; this system has {system.dof} and {len(names)}."
            )
        inertia = np.diag(np.asarray(system.mass(jnp.asarray(q), system.nominal)))
        kp, kd, ka = (np.diag(np.asarray(g, float)) for g in (gains.kp, gains.kd, gains.ka))
        omega = np.sqrt(kp / inertia)
        zeta = kd / (2.0 * omega * inertia)
        kinds = tuple(dict.fromkeys(parameter_kind(n) for n in names))
        kind_of = tuple(kinds.index(parameter_kind(n)) for n in names)
        level = np.array(
            [np.exp(np.mean(np.log(ka[np.equal(kind_of, i)]))) for i in range(len(kinds))]
        )
        ratio = ka / level[list(kind_of)]
        return cls(
            log_omega=jnp.log(jnp.asarray(omega)),
            log_zeta=jnp.log(jnp.asarray(zeta)),
            log_adaptation=jnp.log(jnp.asarray(level)),
            inertia=tuple(float(v) for v in inertia),
            kinds=kinds,
            kind_of=kind_of,
            ratio=tuple(float(v) for v in ratio),
        )

    def to_gains(self) -> Gains:
        inertia = jnp.asarray(self.inertia)
        omega, zeta = jnp.exp(self.log_omega), jnp.exp(self.log_zeta)
        level = jnp.exp(self.log_adaptation)[jnp.asarray(self.kind_of, int)]
        return Gains(
            jnp.diag(omega**2 * inertia),
            jnp.diag(2.0 * zeta * omega * inertia),
            jnp.diag(level * jnp.asarray(self.ratio)),
        )

    def describe(self) -> dict:
        return {
            "parameterization": "natural_frequency",
            "omega_rad_s": np.exp(np.asarray(self.log_omega)).tolist(),
            "zeta": np.exp(np.asarray(self.log_zeta)).tolist(),
            "adaptation_by_kind": dict(
                zip(self.kinds, np.exp(np.asarray(self.log_adaptation)).tolist(), strict=True)
            ),
            "nominal_inertia": list(self.inertia),
        }


#: The kind of an inertial parameter of a robot body, by the suffix of its name.
_ROBOT_KINDS = {
    "m": "mass",
    "mcx": "first_moment",
    "mcy": "first_moment",
    "mcz": "first_moment",
}


def parameter_kind(name: str) -> str:
    """The kind of an uncertain parameter, from its name: a robot body's ``<body>.m`` is
    ``"mass"``, ``.mcx/.mcy/.mcz`` ``"first_moment"``, ``.ixx`` ... ``"inertia"``; any
    other name without its trailing digits (``m1 -> "m"``, ``d2 -> "d"``: the paper's
    masses and dampers; a robot's joint friction ``d3 -> "d"``)."""
    if "." in name:
        suffix = name.rsplit(".", 1)[1]
        return _ROBOT_KINDS.get(suffix, "inertia")
    return re.sub(r"\d+$", "", name) or name


def diagonals(params: AbstractGainParameters) -> dict:
    """The gains' diagonals, computed without validating them (after a bad optimizer
    step they may have overflowed)."""
    if isinstance(params, PositiveGains):
        to = _from_log_diagonal if params.parameterization == "log" else _from_cholesky_raw
        raws = {"kp": params.kp_raw, "kd": params.kd_raw, "ka": params.ka_raw}
        return {n: np.diag(np.asarray(to(r))).tolist() for n, r in raws.items()}
    inertia = np.asarray(params.inertia)
    omega, zeta = np.exp(np.asarray(params.log_omega)), np.exp(np.asarray(params.log_zeta))
    level = np.exp(np.asarray(params.log_adaptation))[list(params.kind_of)]
    return {
        "kp": (omega**2 * inertia).tolist(),
        "kd": (2.0 * zeta * omega * inertia).tolist(),
        "ka": (level * np.asarray(params.ratio)).tolist(),
    }


def flat_parameters(params: AbstractGainParameters):
    """``(flat, unravel)``: the array fields as one vector and the inverse map."""
    return jax.flatten_util.ravel_pytree(params)


def all_finite(params: AbstractGainParameters) -> bool:
    return all(math.isfinite(v) for vs in diagonals(params).values() for v in vs)


def _from_log_diagonal(raw):
    return jnp.diag(jnp.exp(raw))


def _from_cholesky_raw(raw):
    lower = jnp.tril(raw, -1) + jnp.diag(jnp.exp(jnp.diag(raw)))
    return lower @ lower.T


def _cholesky_raw(gain):
    lower = jnp.linalg.cholesky(gain)
    return jnp.tril(lower, -1) + jnp.diag(jnp.log(jnp.diag(lower)))
