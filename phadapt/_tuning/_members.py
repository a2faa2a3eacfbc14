"""Who the members of a tuning batch are: initial states, real parameters and noise
streams drawn from a key, or given as flat initial states."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._batch import member_inputs, member_noise_key
from .._checks import is_integer, refuse_beyond_memory
from .._controllers import AbstractController
from .._custom_types import Array, Float
from .._sim import NUM_INTEGRALS, StateLayout, check_closed_loop, check_key, initial_state
from .._systems import MechanicalSystem
from ._cost import TuningCost


class TuningMembers(eqx.Module):
    """The members of a tuning batch: flat initial states, each one's real parameters
    and the key of its sensor and disturbance noise under a `Deployment`
    (`sample_members`).

    **Fields:** `x0` ``(n, state)``, `theta` ``(n, m)``, `noise_keys` ``(n,)`` typed
    ``jax.random.key``s.
    """

    x0: Float[Array, "n state"]
    theta: Float[Array, "n m"]
    noise_keys: Array

    @property
    def size(self) -> int:
        return int(self.x0.shape[0])


def sample_members(
    system: MechanicalSystem,
    controller: AbstractController,
    cost: TuningCost,
    n: int,
    key: jax.Array | None = None,
) -> TuningMembers:
    """`n` members drawn from the cost's distribution (`TuningCost`): member ``i`` from
    ``fold_in(key, i)`` with a `sampler`, as `phadapt.monte_carlo` draws them, and its
    noise from ``fold_in(fold_in(key, i), NOISE_STREAM)``, as `phadapt.monte_carlo`'s.

    **Arguments:**

    - `system`, `controller`: the closed loop.
    - `cost`: a `TuningCost` (its `sampler`, or its `q0_spread` and `p0`).
    - `n`: the number of members; `key`: a ``jax.random.key`` (``None``:
      ``jax.random.key(0)``).

    **Returns:** a `TuningMembers`.

    **Raises:** `ValueError` for a `cost` that is not a `TuningCost`, an `n` that is not
    an integer >= 0, a `key` that is not a ``jax.random.key``, a controller built for a
    system of other sizes, or a sampler whose draws do not fit the system.
    """
    check_closed_loop(system, controller)
    check_key(key)
    key = jax.random.key(0) if key is None else key
    if not isinstance(cost, TuningCost):
        raise ValueError(f"`cost` must be a TuningCost, got {type(cost).__name__}.")
    if not is_integer(n) or n < 0:
        raise ValueError(f"`n` must be an integer >= 0, got {n!r}.")
    noise_keys = noise_keys_of(key, n)
    if cost.sampler is None:
        qbar0 = jax.random.uniform(
            key, (n, system.dof), minval=-cost.q0_spread, maxval=cost.q0_spread, dtype=float
        )
        qd0 = controller.trajectory(0.0)
        p0 = jnp.full(system.dof, cost.p0)
        x0 = jax.vmap(lambda e: initial_state(system, controller, qd0 + e, p0))(qbar0)
        theta = jnp.broadcast_to(system.real, (n, system.num_parameters))
        return TuningMembers(x0, theta, noise_keys)

    def one(i):
        _, safe, _ = member_inputs(cost.sampler, key, i, system, controller)
        x0 = initial_state(system.with_real(safe.theta), controller, safe.q0, safe.p0)
        return x0, safe.theta

    x0, theta = jax.vmap(one)(jnp.arange(n))
    return TuningMembers(x0, theta, noise_keys)


def noise_keys_of(key, n: int):
    """The noise keys of members ``0..n-1`` drawn from `key` (`member_noise_key`)."""
    return jax.vmap(lambda i: member_noise_key(key, i))(jnp.arange(n))


def sample_initial_states(system, controller, cost, n, key=None) -> Float[Array, "n state"]:
    """The flat initial states of `sample_members`.

    **Arguments:** as `sample_members`.

    **Returns:** an array ``(n, state)``, one flat state (`initial_state`) per row.

    **Raises:** `ValueError` as `sample_members`.
    """
    return sample_members(system, controller, cost, n, key).x0


def as_members(system, controller, members) -> TuningMembers:
    """`members` (a `TuningMembers`, or flat initial states with the system's real
    parameters and the noise of ``jax.random.key(0)``), checked against this closed loop
    (shapes only: safe under a trace)."""
    check_closed_loop(system, controller)
    if not isinstance(members, TuningMembers):
        x0 = members
        check_states(system, controller, x0)
        n = np.shape(x0)[0]
        members = TuningMembers(
            jnp.asarray(x0),
            jnp.broadcast_to(system.real, (n, system.num_parameters)),
            noise_keys_of(jax.random.key(0), n),
        )
    check_states(system, controller, members.x0)
    if np.shape(members.theta) != (members.x0.shape[0], system.num_parameters):
        raise ValueError(
            f"`theta` must be ({members.x0.shape[0]}, {system.num_parameters}), got "
            f"{np.shape(members.theta)}."
        )
    return members


def initial_state_size(system, controller) -> int:
    """The length of the flat state of `initial_state` for this closed loop."""
    return StateLayout(system.dof, controller.num_adaptive_states(system)).size


def check_states(system, controller, x0s) -> None:
    """Refuse `x0s` that are not a non-empty batch of flat initial states of this closed
    loop (shapes only: safe under a trace)."""
    check_closed_loop(system, controller)
    size = initial_state_size(system, controller)
    shape = np.shape(x0s)
    if len(shape) != 2 or shape[0] < 1 or shape[1] != size:
        raise ValueError(
            f"`x0s` must be a batch of flat initial states, shape (n, {size}) with n >= 1 "
            f"(`sample_initial_states`), got {shape}."
        )


def check_member_memory(
    system: MechanicalSystem, train_batch: int, heldout_batch: int, *, num_save: int = 2
) -> None:
    """Refuse, before anything is drawn or written, batches whose members cannot fit in
    this machine's memory.

    Each member holds at least its initial state, real parameters and noise key, and its
    solve its state at `num_save` save times: a lower bound on what a step needs (the
    gradients take more), so what it refuses could never run.

    **Arguments:**

    - `system`: the tuned system.
    - `train_batch`, `heldout_batch`: the members of a training step and of the
      held-out evaluation.
    - `num_save`: the save times of each solve (`TuningCost.save_times`).

    **Returns:** `None`.

    **Raises:** `ValueError` with the estimate, naming the batches.
    """
    state = 2 * system.dof + system.num_parameters + NUM_INTEGRALS
    per_member = 8 * (state * (1 + int(num_save)) + system.num_parameters + 2)
    refuse_beyond_memory(
        (int(train_batch) + int(heldout_batch)) * per_member,
        f"A training batch of {train_batch} and a held-out batch of {heldout_batch} "
        f"members ({per_member} bytes each at least)",
        "use a smaller --batch or --heldout",
    )
