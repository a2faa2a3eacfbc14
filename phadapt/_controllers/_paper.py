"""The controller settings of the paper's Sec. IV example: gains and desired motion."""

from ._gains import Gains
from ._trajectory import Sinusoid

PAPER_KP = (20.0, 20.0)
"""The diagonal of Kp in Sec. IV: (20, 20)."""
PAPER_KD = (10.0, 10.0)
"""The diagonal of Kd in Sec. IV: (10, 10)."""
PAPER_KA = (3.0, 3.0, 10.0, 10.0)
"""The diagonal of Ka in Sec. IV: (3, 3, 10, 10) for (m1, m2, d1, d2)."""


def paper_gains() -> Gains:
    """The gains of Sec. IV: Kp = diag(20, 20), Kd = diag(10, 10), Ka = diag(3, 3, 10, 10).

    **Returns:** a `Gains`.
    """
    return Gains.diagonal(PAPER_KP, PAPER_KD, PAPER_KA)


def paper_trajectory() -> Sinusoid:
    """The desired motion of Sec. IV: q_1d = q_2d = sin(t), eq. (42)-(43) with c = omega = 1.

    **Returns:** a `Sinusoid`.
    """
    return Sinusoid(amplitude=(1.0, 1.0), frequency=(1.0, 1.0))
