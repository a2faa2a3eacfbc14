"""The paper's studies (Dirksz & Scherpen, CCA 2010): the Sec. IV example (Figures 2-4),
the Sec. V initial-error sweep and the excitation study of the 2R arm.

    import phadapt.paper
    summary = phadapt.paper.reproduce("results")
"""

from .._batch import RadialSampler as RadialSampler
from .._controllers import PAPER_KA as PAPER_KA, PAPER_KD as PAPER_KD, PAPER_KP as PAPER_KP
from .._systems import PAPER_CONSTANTS as PAPER_CONSTANTS, PAPER_PARAMETERS as PAPER_PARAMETERS
from ._before_the_robot import (
    drift_study as drift_study,
    format_drift_table as format_drift_table,
    format_initialization_table as format_initialization_table,
    initialization_study as initialization_study,
)
from ._excitation_study import excitation_study as excitation_study
from ._reproduce import (
    format_summary as format_summary,
    paper_numbers as paper_numbers,
    reproduce as reproduce,
)
from ._sweep import (
    SweepResult as SweepResult,
    initial_error_sweep as initial_error_sweep,
    sec5_finding as sec5_finding,
)

__all__ = [
    "PAPER_CONSTANTS",
    "PAPER_KA",
    "PAPER_KD",
    "PAPER_KP",
    "PAPER_PARAMETERS",
    "RadialSampler",
    "SweepResult",
    "drift_study",
    "excitation_study",
    "format_drift_table",
    "format_initialization_table",
    "format_summary",
    "initial_error_sweep",
    "initialization_study",
    "paper_numbers",
    "reproduce",
    "sec5_finding",
]
