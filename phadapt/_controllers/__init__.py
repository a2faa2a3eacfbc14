"""Controllers layer: gains, desired trajectories and the control laws (the paper's (30),
(33)-(34), and the classical Slotine-Li, computed-torque and PD+ laws). Imports only the
systems layer."""

from ._base import (
    AbstractAdaptiveLaw as AbstractAdaptiveLaw,
    AbstractController as AbstractController,
    AbstractNominalLaw as AbstractNominalLaw,
)
from ._computed_torque import (
    ComputedTorque as ComputedTorque,
    PDPlusFeedforward as PDPlusFeedforward,
)
from ._gains import Gains as Gains
from ._paper import (
    PAPER_KA as PAPER_KA,
    PAPER_KD as PAPER_KD,
    PAPER_KP as PAPER_KP,
    paper_gains as paper_gains,
    paper_trajectory as paper_trajectory,
)
from ._ph import (
    AdaptivePH as AdaptivePH,
    NominalTracking as NominalTracking,
    regressor as regressor,
    tracking_input as tracking_input,
)
from ._robust import (
    AbstractAdaptation as AbstractAdaptation,
    DeadZone as DeadZone,
    PlainAdaptation as PlainAdaptation,
    Projection as Projection,
    SigmaModification as SigmaModification,
)
from ._slotine_li import (
    SlotineLi as SlotineLi,
    reference_torque as reference_torque,
    slotine_li_regressor as slotine_li_regressor,
)
from ._trajectory import (
    AbstractTrajectory as AbstractTrajectory,
    BlendedTrajectory as BlendedTrajectory,
    FunctionTrajectory as FunctionTrajectory,
    Sinusoid as Sinusoid,
    as_trajectory as as_trajectory,
    quintic_blend as quintic_blend,
)
