"""A `Chain` whose link offsets and gravity are traced parameters (the built-in planar
chains) split into its constant part and the traced values: the ``custom_jvp`` rules of
`_kinematics` take the traced values as an argument, since a rule may not close over a
tracer. A URDF's chain is constant throughout."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._urdf import Chain


def lifted_gravity(chain: Chain):
    """``a_g = [0; -g]``, the base acceleration that stands for gravity: numpy for a URDF's
    constant gravity (folded into the program), JAX where it is a parameter."""
    if isinstance(chain.gravity, jax.Array):
        return jnp.concatenate([jnp.zeros(3, chain.gravity.dtype), -chain.gravity])
    return np.concatenate([np.zeros(3), -np.asarray(chain.gravity, float)])


def gravity_vector(chain: Chain):
    g = chain.gravity
    return g if isinstance(g, jax.Array) else np.asarray(g, float)


def traced_part(chain: Chain):
    """A built-in chain's traced geometry (link offsets, gravity), handed to the
    ``custom_jvp`` rules as an argument (a rule may not close over a tracer); ``None`` for
    a URDF's constant chain. No derivative is taken in it."""
    if chain.offsets is None and not isinstance(chain.gravity, jax.Array):
        return None
    return chain.offsets, chain.gravity


def constant_part(chain: Chain) -> Chain:
    if traced_part(chain) is None:
        return chain
    return dataclasses.replace(chain, offsets=None, gravity=np.zeros(3))


def with_traced(chain: Chain, traced) -> Chain:
    if traced is None:
        return chain
    return dataclasses.replace(chain, offsets=traced[0], gravity=traced[1])
