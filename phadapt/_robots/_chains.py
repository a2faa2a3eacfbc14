"""The built-in k-link planar chain as a kinematic tree, through the robots' recursions.

Joint ``i`` turns about ``z``; link ``i``'s frame sits ``l_{i-1}`` along the ``x`` axis
of link ``i - 1`` (at the base for ``i = 1``), its centre of mass ``r_i`` along its own
``x`` axis; mass ``m_i``, inertia ``I_i`` about the centre, gravity ``g`` along ``-y``.
The chain's own parameters map onto each body's 10 inertial parameters about its joint
frame (`_parameters`) as

    (m_i, m_i r_i, 0, 0, 0, 0, 0, 0, 0, I_i + m_i r_i^2),

affine in ``m_i`` and ``I_i`` (A.4), so the composite-rigid-body algorithm, the mass
action and the parameter covector of `_kinematics` serve it as they serve a URDF arm, in
``O(k)`` per product instead of autodiff through a ``k x k`` ``M(q)``. Only ``z`` turns
enter the dynamics, so the other rotational entries are left at zero.
"""

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from .._systems import MechanicalSystem
from .._systems._models import (
    chain_parameters,
    planar_chain_autodiff,
    planar_chain_damping,
)
from ._build import recursive_functions
from ._urdf import Chain


def _lengths(k, params):
    return [params[f"l{i}"] for i in range(1, k)]


@functools.cache
def _planar_functions(k: int) -> dict:
    """The model functions of the k-link chain, built once per ``k``: two chains of the
    same length have equal static fields, so what was compiled for one serves the next."""
    index = np.arange(k)
    template = Chain(
        base_link="base",
        tip_link=f"link{k}",
        joint_names=tuple(f"joint{i + 1}" for i in index),
        joint_types=("revolute",) * k,
        placements=np.broadcast_to(np.eye(4), (k, 4, 4)).copy(),
        axes=np.broadcast_to([0.0, 0.0, 1.0], (k, 3)).copy(),
        limits=np.broadcast_to([-np.inf, np.inf], (k, 2)).copy(),
        link_names=tuple(f"link{i + 1}" for i in index),
        link_body=index,
        link_maps=np.broadcast_to(np.eye(10), (k, 10, 10)).copy(),
        link_parameters=np.zeros((k, 10)),
        frames={},
        gravity=np.zeros(3),
    )

    def chain_of(params):
        zero = jnp.zeros_like(params["g"])
        offsets = [jnp.stack([zero, zero, zero])]
        offsets += [jnp.stack([length + zero, zero, zero]) for length in _lengths(k, params)]
        gravity = jnp.stack([zero, -params["g"], zero])
        return dataclasses.replace(template, offsets=jnp.stack(offsets), gravity=gravity)

    def body_parameters(params):
        rows = []
        for i in range(1, k + 1):
            m, r, inertia = params[f"m{i}"], params[f"r{i}"], params[f"I{i}"]
            zero = jnp.zeros_like(m * r)
            rows.append(jnp.stack([m + zero, m * r, *(zero,) * 7, inertia + m * r**2 + zero]))
        return jnp.stack(rows)

    mass, energy, fast_paths = recursive_functions(chain_of, body_parameters)
    return {
        "mass_matrix": mass,
        "potential": energy,
        "damping": planar_chain_damping,
        "fast_paths": fast_paths,
    }


#: The fewest links from which `planar_chain` takes the recursions by default: below, the
#: generic path's few autodiff products cost less than the recursions' spatial algebra
#: (measured per trajectory in benchmarks/README.md, "chain links k").
RECURSIVE_FROM_LINKS = 5


def planar_chain(
    k: int,
    uncertain=None,
    constants=None,
    gravity: float = 0.0,
    *,
    recursive: bool | None = None,
) -> MechanicalSystem:
    """A k-link planar chain (any ``k >= 1``): revolute joints about ``z``, link ``i`` of
    length ``l_i`` with its centre of mass ``r_i`` along it, mass ``m_i``, inertia ``I_i``
    about the centre, viscous friction ``d_i``, gravity ``g`` along ``-y``.

    Past `RECURSIVE_FROM_LINKS - 1` links its dynamics are the robots' recursions (the
    composite-rigid-body algorithm for ``M(q)`` and the ``O(k)`` products of
    `RobotDynamics`), so a long chain costs what its recursion does, not autodiff through
    ``M(q)``; a short one keeps ``M(q)`` from the link Jacobians and autodiff, which is
    cheaper there. With the defaults, ``planar_chain(2)`` is `planar_2r` and
    ``planar_chain(2, gravity=9.81)`` is `vertical_2r`.

    **Arguments:**

    - `k`: the number of links.
    - `uncertain`: ``{name: (nominal, real)}``; default Table I repeated per link: ``m_i``
      (nominal 1.2, real 1) and ``d_i`` (nominal 0, real 1). Any constant (say ``I3``) may
      instead be declared uncertain.
    - `constants`: ``l_1..l_{k-1}``, ``r_1..r_k``, ``I_1..I_k`` default to one and ``g`` to
      `gravity`.
    - `gravity`: ``g`` along ``-y`` (0: the horizontal plane).
    - `recursive`: ``True`` the recursions, ``False`` ``M(q)`` from the link Jacobians and
      every derivative by autodiff (the generic path), the same numbers to rounding;
      ``None`` (default): the recursions from `RECURSIVE_FROM_LINKS` links on. An uncertain ``l_i``, ``r_i`` or ``g`` takes the generic
      path too: the recursions take no derivative in the geometry, and the bodies are not
      affine in ``r_i`` (A.4's check names it).

    **Returns:** a `MechanicalSystem` with ``dof = k``.

    **Raises:** `ValueError` if `k` is not a positive int or a link constant is missing.
    """
    uncertain, constants = chain_parameters(k, uncertain, constants, gravity)
    # the recursions' parameter covector is exact for parameters the bodies are affine in
    affine = {f"{n}{i}" for n in ("m", "I", "d") for i in range(1, k + 1)}
    if recursive is None:
        recursive = k >= RECURSIVE_FROM_LINKS
    if not recursive or not set(uncertain) <= affine:
        return planar_chain_autodiff(k, uncertain, constants, gravity)
    return MechanicalSystem(
        dof=k, uncertain=uncertain, constants=constants, **_planar_functions(k)
    )
