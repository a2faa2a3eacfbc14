"""Tuning layer: gains tuned through the solve (optax), the gradient-free baselines and
the error envelope. Imports the systems, controllers, simulation and batch layers."""

from ._baselines import cma_es_tune as cma_es_tune, nelder_mead_tune as nelder_mead_tune
from ._batch_cost import (
    MemberCost as MemberCost,
    batch_cost as batch_cost,
    batch_cost_and_grad as batch_cost_and_grad,
    batch_cost_parts as batch_cost_parts,
    default_adjoint as default_adjoint,
    training_deployment as training_deployment,
)
from ._checkpoint import CHECKPOINT_NAME as CHECKPOINT_NAME
from ._cost import TuningCost as TuningCost
from ._envelope import error_envelope as error_envelope
from ._members import (
    TuningMembers as TuningMembers,
    check_member_memory as check_member_memory,
    sample_initial_states as sample_initial_states,
    sample_members as sample_members,
)
from ._parameters import (
    AbstractGainParameters as AbstractGainParameters,
    NaturalFrequencyGains as NaturalFrequencyGains,
    PositiveGains as PositiveGains,
    parameter_kind as parameter_kind,
)
from ._problem import PARAMETERIZATIONS as PARAMETERIZATIONS, TuningProblem as TuningProblem
from ._run import TuningResult as TuningResult, start_parameters as start_parameters
from ._tune import tune as tune
