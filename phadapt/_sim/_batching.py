"""How a batch of members is solved: the batching strategies of `monte_carlo`.

Each is an equinox module passed in, as diffrax passes a solver or a step-size
controller: its fields say how the chunk is traced and compiled, and nothing else
(no setting of the calling thread) does. `automatic_batching` is the default choice.
"""

import dataclasses

import equinox as eqx

from ._options import SolverOptions
from ._own_steps import MEMBERS_PER_LOOP, own_steps_apply
from ._sampled import Deployment

#: Members x simulated seconds from which the automatic choice unrolls the solver's
#: stages of a vmapped solve: it runs faster per member but compiles longer, which runs
#: this long pay back (benchmarks/NOTES.md, "Unrolled stages where they pay").
UNROLL_MIN_MEMBER_SECONDS = 8192 * 40.0


class AbstractBatching(eqx.Module):
    """How `monte_carlo` solves the members of a chunk: `Vmapped`, `OwnSteps` or
    `SharedStep` (`automatic_batching` picks one)."""


class Vmapped(AbstractBatching):
    """Each member its own adaptive solve, ``jax.vmap`` over the members (the
    right-hand side and the observation on batch-last lanes where they run there).

    **Fields:**

    - `unroll_stages`: unroll the solver's stages (`UnrolledERK`): faster per member,
      longer to compile; pays for long runs.
    - `compile_once`: compile the chunk for one evaluation (LLVM unoptimised, stages not
      unrolled): for a run of one chunk, whose compile is most of its cost.
    """

    unroll_stages: bool = eqx.field(default=True, static=True)
    compile_once: bool = eqx.field(default=False, static=True)


class OwnSteps(AbstractBatching):
    """Each member its own adaptive steps, the members of a device's share stepping
    together in batch-last loops (`solve_own_steps`): the steps and numbers of `Vmapped`
    to rounding, faster. Needs solver options that `own_steps_apply` takes and no
    deployment; where the right-hand side does not run on lanes, the members are solved
    as `otherwise` says.

    **Fields:**

    - `members_per_loop`: members per loop; a device's share runs its loops one after
      another, each waiting only for its own slowest member.
    - `otherwise`: the `Vmapped` solve where the right-hand side does not run on lanes.
    - `compile_once`: as `Vmapped`'s.
    """

    members_per_loop: int = eqx.field(default=MEMBERS_PER_LOOP, static=True)
    otherwise: Vmapped = Vmapped()
    compile_once: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        if isinstance(self.members_per_loop, bool) or not (
            isinstance(self.members_per_loop, int) and self.members_per_loop >= 1
        ):
            raise ValueError(
                f"`members_per_loop` must be a positive int, got {self.members_per_loop!r}."
            )
        if not isinstance(self.otherwise, Vmapped):
            raise ValueError(f"`otherwise` must be a Vmapped, got {self.otherwise!r}.")


class SharedStep(AbstractBatching):
    """Each device's share of a chunk as one batch-last solve whose step follows the
    worst finite member's error (`solve_batch`): no member less accurate, faster on CPU;
    but the members of a shard share the step count, so one stiff member slows its
    shard and reaching ``max_steps`` fails the whole shard. No deployment.

    **Fields:**

    - `compile_once`: as `Vmapped`'s.
    """

    compile_once: bool = eqx.field(default=False, static=True)


def automatic_batching(
    options: SolverOptions,
    deployment: Deployment | None,
    n: int,
    t1: float,
    *,
    compile_once: bool = False,
) -> OwnSteps | Vmapped:
    """The default of `monte_carlo` (``batching=None``): each member its own steps.

    `OwnSteps()` (falling back to `Vmapped` where the right-hand side does not run on
    lanes) where there is no deployment and the options allow it, else `Vmapped`; the
    vmapped solve unrolls its solver's stages for a run of at least
    `UNROLL_MIN_MEMBER_SECONDS` members x simulated seconds.

    **Arguments:**

    - `options`: the run's `SolverOptions`; `OwnSteps` needs `own_steps_apply` (an
      explicit Runge-Kutta solver, a PID controller, a given ``dt0``: the defaults).
    - `deployment`: the run's `Deployment`, or None (the continuous loop).
    - `n`, `t1`: the number of members and the simulated seconds of each.
    - `compile_once`: as in `Vmapped`.

    **Returns:** an `OwnSteps` or a `Vmapped`.
    """
    vmapped = Vmapped(
        unroll_stages=n * float(t1) >= UNROLL_MIN_MEMBER_SECONDS, compile_once=compile_once
    )
    if deployment is None and own_steps_apply(options):
        return OwnSteps(otherwise=vmapped, compile_once=compile_once)
    return vmapped


#: The names `monte_carlo` takes for `batching`, and what each becomes.
BATCHING_NAMES = ("per-member", "shared-step")


def batching_name(batching: AbstractBatching) -> str:
    """The name of `batching` in a run's summary and checkpoints: ``"shared-step"`` or
    ``"per-member"`` (each member its own steps)."""
    return "shared-step" if isinstance(batching, SharedStep) else "per-member"


def with_rolled_stages(batching: AbstractBatching) -> AbstractBatching:
    """`batching` with any vmapped solve keeping its solver's stage loop (a few members,
    whose compile outweighs what unrolled stages save)."""
    if isinstance(batching, Vmapped):
        return dataclasses.replace(batching, unroll_stages=False)
    if isinstance(batching, OwnSteps):
        return dataclasses.replace(batching, otherwise=with_rolled_stages(batching.otherwise))
    return batching
