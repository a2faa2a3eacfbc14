"""Built-in models: the paper's 2R planar arm (Sec. IV) and its defaults."""

import jax.numpy as jnp

from ._gains import Gains
from ._system import MechanicalSystem
from ._trajectory import Sinusoid

#: Table I of the paper: (nominal, real) for the uncertain parameters.
PAPER_PARAMETERS = {"m1": (1.2, 1.0), "m2": (1.2, 1.0), "d1": (0.0, 1.0), "d2": (0.0, 1.0)}
#: All link constants equal one in the paper's example.
PAPER_CONSTANTS = {"l1": 1.0, "r1": 1.0, "r2": 1.0, "I1": 1.0, "I2": 1.0}
PAPER_KP = (20.0, 20.0)
PAPER_KD = (10.0, 10.0)
PAPER_KA = (3.0, 3.0, 10.0, 10.0)


def planar_2r_mass_matrix(q, params):
    """M(q) of the 2R planar arm, eq. (41)."""
    m1, m2 = params["m1"], params["m2"]
    l1, r1, r2, i1, i2 = (params[n] for n in ("l1", "r1", "r2", "I1", "I2"))
    a1 = m1 * r1**2 + m2 * l1**2 + i1
    a2 = m2 * r2**2 + i2
    b = m2 * l1 * r2
    c2 = jnp.cos(q[1])
    return jnp.stack(
        [
            jnp.stack([a1 + a2 + 2 * b * c2, a2 + b * c2]),
            jnp.stack([a2 + b * c2, a2 + 0 * c2]),
        ]
    )


def planar_2r_damping(q, qdot, params):
    """D = diag(d1, d2): viscous joint friction."""
    del qdot
    return jnp.diag(jnp.stack([params["d1"], params["d2"]])).astype(q.dtype)


def planar_2r(uncertain=None, constants=None) -> MechanicalSystem:
    """The paper's 2R planar manipulator in the horizontal plane (Sec. IV, no gravity).

    Uncertain parameters ``m1, m2, d1, d2`` default to Table I; link constants
    ``l1, r1, r2, I1, I2`` default to one.
    """
    return MechanicalSystem(
        mass_matrix=planar_2r_mass_matrix,
        damping=planar_2r_damping,
        dof=2,
        uncertain=PAPER_PARAMETERS if uncertain is None else uncertain,
        constants={**PAPER_CONSTANTS, **(constants or {})},
    )


def paper_gains() -> Gains:
    """Kp = diag(20, 20), Kd = diag(10, 10), Ka = diag(3, 3, 10, 10) (Sec. IV)."""
    return Gains.diagonal(PAPER_KP, PAPER_KD, PAPER_KA)


def paper_trajectory() -> Sinusoid:
    """q_1d = q_2d = sin(t), eq. (42)-(43) with c = omega = 1."""
    return Sinusoid(amplitude=(1.0, 1.0), frequency=(1.0, 1.0))
