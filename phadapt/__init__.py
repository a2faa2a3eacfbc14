"""phadapt: differentiable simulation and gain tuning of adaptive tracking controllers
for fully actuated port-Hamiltonian mechanical systems (Dirksz & Scherpen, CCA 2010)."""

import jax

# Simulation accuracy needs float64 (the energy balance (38) is checked to ~1e-10).
jax.config.update("jax_enable_x64", True)

from ._closed_loop import (
    ClosedLoopSolution as ClosedLoopSolution,
    Status as Status,
    initial_state as initial_state,
    lyapunov as lyapunov,
    simulate as simulate,
    solve as solve,
    vector_field as vector_field,
)
from ._compare import Comparison as Comparison, compare as compare
from ._computed_torque import (
    ComputedTorque as ComputedTorque,
    PDPlusFeedforward as PDPlusFeedforward,
)
from ._controller import (
    AbstractController as AbstractController,
    AdaptivePH as AdaptivePH,
    NominalTracking as NominalTracking,
    regressor as regressor,
    tracking_input as tracking_input,
)
from ._excitation import (
    Excitation as Excitation,
    desired_excitation as desired_excitation,
    excitation as excitation,
    solution_excitation as solution_excitation,
)
from ._gains import Gains as Gains
from ._gradient_free import nelder_mead_tune as nelder_mead_tune
from ._models import (
    paper_gains as paper_gains,
    paper_trajectory as paper_trajectory,
    pendulum as pendulum,
    planar_2r as planar_2r,
    planar_chain as planar_chain,
    vertical_2r as vertical_2r,
)
from ._montecarlo import (
    MonteCarloResult as MonteCarloResult,
    Sample as Sample,
    SolverOptions as SolverOptions,
    UniformSampler as UniformSampler,
    monte_carlo as monte_carlo,
    settling_time as settling_time,
    solver_options as solver_options,
)
from ._plotting import (
    plot_energy as plot_energy,
    plot_estimates as plot_estimates,
    plot_tracking_errors as plot_tracking_errors,
)
from ._sensitivity import (
    RadialSampler as RadialSampler,
    SweepResult as SweepResult,
    initial_error_sweep as initial_error_sweep,
    sec5_finding as sec5_finding,
)
from ._slotine_li import (
    SlotineLi as SlotineLi,
    coriolis as coriolis,
    reference_torque as reference_torque,
    slotine_li_regressor as slotine_li_regressor,
)
from ._system import MechanicalSystem as MechanicalSystem, check_affine as check_affine
from ._trajectory import (
    AbstractTrajectory as AbstractTrajectory,
    FunctionTrajectory as FunctionTrajectory,
    Sinusoid as Sinusoid,
)
from ._tuning import (
    PositiveGains as PositiveGains,
    TuningCost as TuningCost,
    TuningResult as TuningResult,
    batch_cost as batch_cost,
    sample_initial_states as sample_initial_states,
    tune as tune,
)
from ._tuning_report import error_envelope as error_envelope

__version__ = "0.1.0"
