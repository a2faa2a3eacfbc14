"""Forward kinematics, mass matrix and potential of a serial `Chain`, in plain JAX.

The chain (joint placements, axes) is numpy constants; the inertial parameters are a
traced ``(k, 10)`` array of body parameters (`_parameters`), so every function here is
linear in them and differentiable.

Mass matrix by the composite-rigid-body algorithm (Featherstone, Rigid Body Dynamics
Algorithms, 2008, Sec. 6.2), written in base-frame Plucker coordinates ``[omega; v_0]``
(``v_0`` the velocity of the body point at the base origin): with ``s_i`` the motion
axis of joint ``i`` (revolute ``[z_i; o_i x z_i]``, prismatic ``[0; z_i]``) and

    I_b = [[ I_o,   S(h) ],
           [ S(h)^T, m 1 ]]           (body b about the base origin, base axes)

(METHOD.md, "Inertial parameters", the body's ``pi`` moved to the base frame by
`transform`), the kinetic energy ``1/2 sum_b V_b^T I_b V_b``, ``V_b = sum_{i<=b} s_i q'_i``,
gives

    M_ij(q) = s_i^T C_{max(i,j)} s_j,    C_l = sum_{b >= l} I_b    (composite inertia).

This equals ``sum_b J_b^T I_b J_b``. The potential is ``V = -g^T sum_b h_b`` (``h_b = m_b
p_b + R_b (m c)_b``, the base-frame first moment), so ``rho = dV/dq`` by autodiff.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._parameters import rotational_inertia, transform
from ._urdf import Chain


def _skew(a):
    zero = jnp.zeros((), a.dtype)
    return jnp.stack(
        [
            jnp.stack([zero, -a[2], a[1]]),
            jnp.stack([a[2], zero, -a[0]]),
            jnp.stack([-a[1], a[0], zero]),
        ]
    )


def _rotation(axis: np.ndarray, angle):
    """Rodrigues' formula about the constant unit `axis` (``S``, ``S^2`` are numpy)."""
    a = np.asarray(axis, float)
    s = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + jnp.sin(angle) * s + (1 - jnp.cos(angle)) * (s @ s)


def body_poses(chain: Chain, q):
    """``(R, p)``: ``(k, 3, 3)`` orientations and ``(k, 3)`` origins of the body frames in
    the base frame (forward kinematics, the URDF convention ``T_child = T_parent origin
    motion(q_j)``)."""
    rotation = jnp.eye(3, dtype=q.dtype)
    position = jnp.zeros(3, q.dtype)
    rotations, positions = [], []
    for j in range(chain.dof):
        placement = chain.placements[j]
        position = position + rotation @ placement[:3, 3]
        rotation = rotation @ placement[:3, :3]
        if chain.joint_types[j] == "revolute":
            rotation = rotation @ _rotation(chain.axes[j], q[j])
        else:
            position = position + rotation @ (chain.axes[j] * q[j])
        rotations.append(rotation)
        positions.append(position)
    return jnp.stack(rotations), jnp.stack(positions)


def frame_pose(chain: Chain, q, frame: str):
    """The 4 x 4 pose of any link frame of the chain (e.g. the flange) in the base frame."""
    if frame not in chain.frames:
        raise ValueError(f"Unknown frame {frame!r}; the chain has {sorted(chain.frames)}.")
    body, offset = chain.frames[frame]
    if body < 0:
        return jnp.asarray(offset, q.dtype)
    rotations, positions = body_poses(chain, q)
    top = jnp.concatenate([rotations[body], positions[body][:, None]], axis=1)
    pose = jnp.concatenate([top, jnp.asarray([[0.0, 0.0, 0.0, 1.0]], q.dtype)], axis=0)
    return pose @ offset


def motion_axes(chain: Chain, rotations, positions):
    """``(k, 6)``: the base-frame Plucker axes ``s_i = [omega; v_0]`` of the joints."""
    z = jnp.einsum("jab,jb->ja", rotations, jnp.asarray(chain.axes, rotations.dtype))
    revolute = np.asarray([t == "revolute" for t in chain.joint_types])[:, None]
    omega = jnp.where(revolute, z, 0.0)
    return jnp.concatenate([omega, jnp.where(revolute, jnp.cross(positions, z), z)], axis=1)


def spatial_inertia(pi):
    """The 6 x 6 ``[[I_o, S(h)], [S(h)^T, m 1]]`` of parameters ``pi`` (``[omega; v]``)."""
    s = _skew(pi[1:4])
    top = jnp.concatenate([rotational_inertia(pi), s], axis=1)
    bottom = jnp.concatenate([s.T, pi[0] * jnp.eye(3, dtype=pi.dtype)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def mass_matrix(chain: Chain, q, bodies):
    """``M(q)`` by the composite-rigid-body algorithm (module docstring); `bodies` is the
    ``(k, 10)`` array of body parameters in body frames. Linear in `bodies` (A.4)."""
    k = chain.dof
    rotations, positions = body_poses(chain, q)
    axes = motion_axes(chain, rotations, positions)
    base = jax.vmap(transform)(bodies, rotations, positions)
    inertias = jax.vmap(spatial_inertia)(base)
    composite = jnp.flip(jnp.cumsum(jnp.flip(inertias, 0), axis=0), 0)  # C_l
    pairs = jnp.einsum("ia,lab,jb->lij", axes, composite, axes)
    index = np.arange(k)
    select = (np.maximum.outer(index, index)[None] == index[:, None, None]).astype(q.dtype)
    return jnp.sum(pairs * select, axis=0)


def potential(chain: Chain, q, bodies):
    """``V(q) = -g^T sum_b (m_b p_b + R_b (m c)_b)``: gravity on every moving body."""
    rotations, positions = body_poses(chain, q)
    first_moments = bodies[:, 0:1] * positions + jnp.einsum(
        "bij,bj->bi", rotations, bodies[:, 1:4]
    )
    return -jnp.sum(first_moments @ jnp.asarray(chain.gravity, q.dtype))
