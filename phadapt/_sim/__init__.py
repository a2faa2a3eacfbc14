"""Simulation layer: the closed loop, its solver options, solvers, the per-member and
shared-step solves and the lanes that evaluate right-hand sides elementwise. Imports
the systems and controllers layers."""

from ._batching import (
    AbstractBatching as AbstractBatching,
    OwnSteps as OwnSteps,
    SharedStep as SharedStep,
    Vmapped as Vmapped,
    automatic_batching as automatic_batching,
)
from ._closed_loop import (
    DIVERGENCE_BOUND as DIVERGENCE_BOUND,
    NUM_INTEGRALS as NUM_INTEGRALS,
    ClosedLoopSolution as ClosedLoopSolution,
    Observation as Observation,
    StateLayout as StateLayout,
    Status as Status,
    check_closed_loop as check_closed_loop,
    initial_state as initial_state,
    lyapunov as lyapunov,
    observe as observe,
    rates_and_input as rates_and_input,
    solution_from_states as solution_from_states,
    status_code as status_code,
    vector_field as vector_field,
)
from ._hardware import (
    Actuator as Actuator,
    Disturbance as Disturbance,
    Sensor as Sensor,
)
from ._integrators import (
    ClassicalRK4 as ClassicalRK4,
    UnrolledERK as UnrolledERK,
    fast_solver as fast_solver,
    integrate as integrate,
)
from ._lanes import (
    NotLaneable as NotLaneable,
    lane_batched as lane_batched,
    lane_vmap as lane_vmap,
    lane_vmap_or_vmap as lane_vmap_or_vmap,
)
from ._options import (
    JOB_DEFAULTS as JOB_DEFAULTS,
    JobDefaults as JobDefaults,
    SolverOptions as SolverOptions,
    solver_options as solver_options,
)
from ._own_steps import (
    own_steps_apply as own_steps_apply,
    solve_own_steps as solve_own_steps,
)
from ._sampled import (
    NOISE_STREAM as NOISE_STREAM,
    Deployment as Deployment,
    check_sample_memory as check_sample_memory,
    initialized as initialized,
    solve_sampled as solve_sampled,
)
from ._shared_step import (
    shared_stepsize_controller as shared_stepsize_controller,
    solve_batch as solve_batch,
    worst_member_rms as worst_member_rms,
)
from ._solve import (
    check_deployment as check_deployment,
    check_key as check_key,
    check_save_grid as check_save_grid,
    simulate as simulate,
    simulate_each as simulate_each,
    solve as solve,
    solve_deployed as solve_deployed,
    solve_on_lanes as solve_on_lanes,
)
