"""Tuning layer: gains tuned through the solve (optax), the gradient-free baseline and the
error envelope. Imports the systems, controllers and simulation layers."""

from ._envelope import error_envelope as error_envelope
from ._gradient import (
    CHECKPOINT_NAME as CHECKPOINT_NAME,
    PositiveGains as PositiveGains,
    TuningCost as TuningCost,
    TuningResult as TuningResult,
    batch_cost as batch_cost,
    batch_cost_and_grad as batch_cost_and_grad,
    sample_initial_states as sample_initial_states,
    solve_for_cost as solve_for_cost,
    tune as tune,
)
from ._nelder_mead import nelder_mead_tune as nelder_mead_tune
