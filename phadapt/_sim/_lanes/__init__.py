"""A batch-last ``vmap`` for small right-hand sides: every array element becomes a lane.

``jax.vmap`` of the closed-loop right-hand side keeps each intermediate as a small
array (``[2, 2]``, ``[4]``) with a batch axis, and XLA:CPU spends most of the time
moving those (transposes inserted by the batching rules, the user's ``jnp.stack``,
autodiff's pads and slices): more element moves than flops (see benchmarks/README.md).
`lane_vmap` instead traces the *single-member* function to a jaxpr and evaluates it
with every array element held separately (`_interpreter`): a value of shape ``S`` is a
numpy object array of shape ``S`` whose entries are

- numpy scalars: constants known while tracing (iota, the zeros and ones of autodiff's
  tangent basis), folded on the spot, so ``0 * x`` and ``1 * x`` cost nothing;
- 0-d jax arrays: values shared by all members (gains, time);
- ``[N]`` jax arrays: one value per member, contiguous ("lanes").

Reshapes, slices, transposes and stacks then only rearrange Python references, and
what reaches XLA is elementwise arithmetic on contiguous ``[N]`` vectors, which it
fuses into a few loops: the code a person would write by hand in scalars. The user's
functions are unchanged (they stay plain JAX on small arrays).

Transcendental lanes are computed once and stored, and on CPU ``sin`` and ``cos`` of
the same float64 lane come together from one argument reduction as arithmetic XLA
vectorises (`_transcendentals`, within 1 ulp): XLA:CPU's own do not vectorise. Where the sine and cosine of ``a`` are known, those of ``a + d`` for a small ``d`` (an
RK4 stage's angle) come from them by the angle-addition formulas
(`_shifted_sin_and_cos`, within 2 ulp).

Primitives outside the supported set (`_rules`: control flow, LAPACK, gathers with
traced indices) raise `NotLaneable`; callers then fall back to ``jax.vmap``. So do
functions whose element count makes unrolling unreasonable (`max_scalar_ops`).
`_vmap` holds `lane_vmap` and `lane_batched`, its form for code vmapped from outside.
"""

from ._elements import NotLaneable as NotLaneable
from ._vmap import (
    MAX_SCALAR_OPS as MAX_SCALAR_OPS,
    lane_batched as lane_batched,
    lane_vmap as lane_vmap,
    lane_vmap_or_vmap as lane_vmap_or_vmap,
)
