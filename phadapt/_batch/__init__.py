"""Batch layer: samplers, the chunk engine (vmapped, sharded over devices), Monte Carlo
results and statistics and the controller comparison. Imports the
systems, controllers and simulation layers."""

from ._checkpoint import (
    identity as identity,
    key_json as key_json,
    read_sealed as read_sealed,
    refuse_other as refuse_other,
    write_sealed as write_sealed,
)
from ._compare import (
    CONTROLLERS as CONTROLLERS,
    LABELS as LABELS,
    Comparison as Comparison,
    compare as compare,
    default_controllers as default_controllers,
    format_table as format_table,
    write_comparison as write_comparison,
)
from ._engine import member_noise_key as member_noise_key, solve_member as solve_member
from ._metrics import Metrics as Metrics, settling_time as settling_time
from ._montecarlo import (
    check_memory as check_memory,
    monte_carlo as monte_carlo,
)
from ._result import MonteCarloResult as MonteCarloResult
from ._samplers import (
    PayloadSampler as PayloadSampler,
    RadialSampler as RadialSampler,
    Sample as Sample,
    Sampler as Sampler,
    UniformSampler as UniformSampler,
    member_inputs as member_inputs,
)
from ._summary import (
    NPZ_FIELDS as NPZ_FIELDS,
    envelope as envelope,
    percentiles as percentiles,
    save_results as save_results,
    summarize as summarize,
)
