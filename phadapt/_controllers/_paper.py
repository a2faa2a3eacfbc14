"""The controller settings of the paper's Sec. IV example: gains and desired motion."""

from ._gains import Gains
from ._trajectory import Sinusoid

PAPER_KP = (20.0, 20.0)
PAPER_KD = (10.0, 10.0)
PAPER_KA = (3.0, 3.0, 10.0, 10.0)


def paper_gains() -> Gains:
    """Kp = diag(20, 20), Kd = diag(10, 10), Ka = diag(3, 3, 10, 10) (Sec. IV)."""
    return Gains.diagonal(PAPER_KP, PAPER_KD, PAPER_KA)


def paper_trajectory() -> Sinusoid:
    """q_1d = q_2d = sin(t), eq. (42)-(43) with c = omega = 1."""
    return Sinusoid(amplitude=(1.0, 1.0), frequency=(1.0, 1.0))
