"""phadapt: differentiable simulation and gain tuning of adaptive tracking controllers
for fully actuated port-Hamiltonian mechanical systems (Dirksz & Scherpen, CCA 2010).

The top level holds what a user needs to model, simulate, batch, compare and tune; the
figures are in `phadapt.plot`, the paper's studies in `phadapt.paper`, URDF robots in
`phadapt.robots` and the command line in `phadapt.cli`.

Importing phadapt configures the process once (float64, one XLA host device per core,
no XLA:CPU Eigen pool) unless the user chose otherwise: phadapt/_config.py says what and
how to opt out (``PHADAPT_ENABLE_X64=0``, ``PHADAPT_CPU_DEVICES``). The command line
(`phadapt.cli`) is imported on first use.
"""

from ._config import configure_process as _configure_process

_configure_process()  # before anything else computes: XLA reads it at backend start

from . import paper as paper, plot as plot, robots as robots  # noqa: E402
from ._devices import use_cpu_devices as use_cpu_devices  # noqa: E402


def __getattr__(name: str):
    # `phadapt.cli` is imported on first use, so that `import phadapt` does not load it.
    if name == "cli":
        import importlib

        return importlib.import_module(f"{__name__}.cli")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


from ._analysis import (
    Excitation as Excitation,
    desired_excitation as desired_excitation,
    excitation as excitation,
    solution_excitation as solution_excitation,
)
from ._batch import (
    Comparison as Comparison,
    Metrics as Metrics,
    MonteCarloResult as MonteCarloResult,
    Sample as Sample,
    Sampler as Sampler,
    UniformSampler as UniformSampler,
    compare as compare,
    default_controllers as default_controllers,
    envelope as envelope,
    format_table as format_table,
    monte_carlo as monte_carlo,
    settling_time as settling_time,
    summarize as summarize,
)
from ._cases import SYSTEMS as SYSTEMS, Case as Case, case as case
from ._controllers import (
    AbstractAdaptation as AbstractAdaptation,
    AbstractAdaptiveLaw as AbstractAdaptiveLaw,
    AbstractController as AbstractController,
    AbstractNominalLaw as AbstractNominalLaw,
    AbstractTrajectory as AbstractTrajectory,
    AdaptivePH as AdaptivePH,
    BlendedTrajectory as BlendedTrajectory,
    ComputedTorque as ComputedTorque,
    DeadZone as DeadZone,
    FunctionTrajectory as FunctionTrajectory,
    Gains as Gains,
    NominalTracking as NominalTracking,
    PDPlusFeedforward as PDPlusFeedforward,
    PlainAdaptation as PlainAdaptation,
    Projection as Projection,
    SigmaModification as SigmaModification,
    Sinusoid as Sinusoid,
    SlotineLi as SlotineLi,
    paper_gains as paper_gains,
    paper_trajectory as paper_trajectory,
    reference_torque as reference_torque,
    regressor as regressor,
    slotine_li_regressor as slotine_li_regressor,
    tracking_input as tracking_input,
)
from ._io import package_version as _package_version
from ._robots import planar_chain as planar_chain
from ._sim import (
    AbstractBatching as AbstractBatching,
    Actuator as Actuator,
    ClassicalRK4 as ClassicalRK4,
    ClosedLoopSolution as ClosedLoopSolution,
    Deployment as Deployment,
    Disturbance as Disturbance,
    OwnSteps as OwnSteps,
    Sensor as Sensor,
    SharedStep as SharedStep,
    SolverOptions as SolverOptions,
    Status as Status,
    Vmapped as Vmapped,
    automatic_batching as automatic_batching,
    initial_state as initial_state,
    lyapunov as lyapunov,
    simulate as simulate,
    solve as solve,
    solver_options as solver_options,
    vector_field as vector_field,
)
from ._systems import (
    MechanicalSystem as MechanicalSystem,
    RobotDynamics as RobotDynamics,
    check_affine as check_affine,
    coriolis as coriolis,
    pendulum as pendulum,
    planar_2r as planar_2r,
    vertical_2r as vertical_2r,
)
from ._tuning import (
    NaturalFrequencyGains as NaturalFrequencyGains,
    PositiveGains as PositiveGains,
    TuningCost as TuningCost,
    TuningMembers as TuningMembers,
    TuningProblem as TuningProblem,
    TuningResult as TuningResult,
    batch_cost as batch_cost,
    batch_cost_and_grad as batch_cost_and_grad,
    cma_es_tune as cma_es_tune,
    error_envelope as error_envelope,
    nelder_mead_tune as nelder_mead_tune,
    sample_initial_states as sample_initial_states,
    sample_members as sample_members,
    tune as tune,
)

__version__ = _package_version()

#: The public API, by job (every name is also documented in the API reference).
__all__ = [
    # systems: the plant (12)-(13), the A.4 check, built-in models
    "MechanicalSystem",
    "RobotDynamics",
    "check_affine",
    "coriolis",
    "pendulum",
    "planar_2r",
    "planar_chain",
    "vertical_2r",
    # named cases: system + desired motion + gains ("planar_2r", "chain:4", "panda", ...)
    "SYSTEMS",
    "Case",
    "case",
    # controllers: gains, desired motions, the laws (30), (33)-(34) and classical ones
    "AbstractAdaptiveLaw",
    "AbstractController",
    "AbstractNominalLaw",
    "AbstractTrajectory",
    "AdaptivePH",
    "ComputedTorque",
    "FunctionTrajectory",
    "Gains",
    "NominalTracking",
    "PDPlusFeedforward",
    "Sinusoid",
    "SlotineLi",
    "paper_gains",
    "paper_trajectory",
    "reference_torque",
    "regressor",
    "slotine_li_regressor",
    "tracking_input",
    # before the robot: robust adaptation, trajectory initialization, deployment
    "AbstractAdaptation",
    "Actuator",
    "BlendedTrajectory",
    "DeadZone",
    "Deployment",
    "Disturbance",
    "PlainAdaptation",
    "Projection",
    "Sensor",
    "SigmaModification",
    # simulation: solver options, the closed loop, solves, how a batch is solved
    "AbstractBatching",
    "OwnSteps",
    "SharedStep",
    "Vmapped",
    "automatic_batching",
    "ClassicalRK4",
    "ClosedLoopSolution",
    "SolverOptions",
    "Status",
    "initial_state",
    "lyapunov",
    "simulate",
    "solve",
    "solver_options",
    "vector_field",
    # batches: Monte Carlo and the comparison of controllers
    "Comparison",
    "Metrics",
    "MonteCarloResult",
    "Sample",
    "Sampler",
    "UniformSampler",
    "compare",
    "default_controllers",
    "envelope",
    "format_table",
    "monte_carlo",
    "settling_time",
    "summarize",
    # analysis: persistent excitation of the regressor (31)
    "Excitation",
    "desired_excitation",
    "excitation",
    "solution_excitation",
    # tuning: gains through the solve, the gradient-free baselines
    "NaturalFrequencyGains",
    "PositiveGains",
    "TuningCost",
    "TuningMembers",
    "TuningProblem",
    "TuningResult",
    "batch_cost",
    "batch_cost_and_grad",
    "cma_es_tune",
    "error_envelope",
    "nelder_mead_tune",
    "sample_initial_states",
    "sample_members",
    "tune",
    # machine
    "use_cpu_devices",
    # namespaces: robots from URDF (phadapt.robots), figures (phadapt.plot), the paper's
    # studies (phadapt.paper), the command line (phadapt.cli); each name has one home
    "cli",
    "paper",
    "plot",
    "robots",
]
