"""Forward kinematics, mass matrix, mass action and potential of a serial `Chain`, in plain
JAX.

The chain (joint placements, axes) is numpy constants; the inertial parameters are a
traced ``(k, 10)`` array of body parameters (`_parameters`), so every function here is
linear in them and differentiable.

Everything is written in base-frame Plucker coordinates ``[omega; v_0]`` (``v_0`` the
velocity of the body point at the base origin; Featherstone, Rigid Body Dynamics
Algorithms, 2008, Ch. 2): with ``s_i`` the motion axis of joint ``i`` (revolute
``[z_i; o_i x z_i]``, prismatic ``[0; z_i]``) and

    I_b = [[ I_o,   S(h) ],
           [ S(h)^T, m 1 ]]           (body b about the base origin, base axes)

(METHOD.md, "Inertial parameters", the body's ``pi`` moved to the base frame by
`transform`), the kinetic energy is ``1/2 sum_b V_b^T I_b V_b`` with body velocities
``V_b = sum_{i<=b} s_i q'_i``. Two algorithms follow from it:

- the composite-rigid-body algorithm (Featherstone Sec. 6.2),
  ``M_ij(q) = s_i^T C_{max(i,j)} s_j`` with ``C_l = sum_{b >= l} I_b``, in ``O(k^2)``:
  ``F_j = C_j s_j``, ``P_ij = s_i^T F_j``, ``M = P`` above the diagonal, ``P^T`` below;
- the mass action ``M(q) v`` in ``O(k)`` without forming ``M``, the velocity half of the
  recursive Newton-Euler algorithm (Featherstone Sec. 5.3, no bias terms): body velocities
  ``V_b = sum_{i<=b} s_i v_i``, body momenta ``f_b = I_b V_b``, composite momenta
  ``F_i = sum_{b>=i} f_b``, and ``(M v)_i = s_i^T F_i``.

In the base frame a body inertia is its 10 parameters, so ``C_l`` is a cumulative sum of
10-vectors and ``I V`` is applied from them directly (`inertia_apply`). The potential is
``V = -g^T sum_b h_b`` (``h_b = m_b p_b + R_b (m c)_b``, the base-frame first moment).

The derivatives the closed loop takes (``M'[u] v`` of the mass action, ``rho = dV/dq``)
are written out as ``custom_jvp`` rules rather than left to autodiff through the
kinematics; second and parameter derivatives are autodiff of those rules.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._parameters import rotational_inertia
from ._urdf import Chain, skew_matrix

# Small products as multiplies and sums, not ``dot``: under ``vmap`` a batched 3 x 3 ``dot``
# is one XLA:CPU kernel call each, where elementwise code fuses with its neighbours (as
# `phadapt._systems.matvec`). Sums along the chain are unrolled adds (``k`` is static).


def _mm(a, b):
    """``a @ b`` for (batches of) small matrices."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _mv(a, x):
    """``a @ x`` for (batches of) small matrices."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def _cumsum(x):
    """``sum_{j <= i} x_j`` along the chain (axis 0)."""
    return jnp.cumsum(x, axis=0)


def _reverse_cumsum(x):
    """``sum_{j >= i} x_j`` along the chain (axis 0)."""
    return jnp.flip(jnp.cumsum(jnp.flip(x, 0), axis=0), 0)


def body_poses(chain: Chain, q):
    """``(R, p)``: ``(k, 3, 3)`` orientations and ``(k, 3)`` origins of the body frames in
    the base frame (forward kinematics, the URDF convention ``T_child = T_parent origin
    motion(q_j)``).

    A revolute joint's rotation is Rodrigues' formula about its constant axis, folded into
    the constant placement: ``P (1 + sin q S + (1 - cos q) S^2)`` with numpy ``P``, ``P S``,
    ``P S^2``, so each joint costs one 3 x 3 product."""
    rotation, position = None, jnp.zeros(3, q.dtype)
    rotations, positions = [], []
    for j in range(chain.dof):
        placement = np.asarray(chain.placements[j], float)
        fixed, offset = placement[:3, :3], placement[:3, 3]
        position = position + (offset if rotation is None else _mv(rotation, offset))
        if chain.joint_types[j] == "revolute":
            s = skew_matrix(np.asarray(chain.axes[j], float))
            local = fixed + jnp.sin(q[j]) * (fixed @ s) + (1 - jnp.cos(q[j])) * (fixed @ s @ s)
        else:
            local = jnp.asarray(fixed, q.dtype)
        rotation = local if rotation is None else _mm(rotation, local)
        if chain.joint_types[j] != "revolute":
            position = position + _mv(rotation, np.asarray(chain.axes[j], float)) * q[j]
        rotations.append(rotation)
        positions.append(position)
    return jnp.stack(rotations).astype(q.dtype), jnp.stack(positions).astype(q.dtype)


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
    z = _mv(rotations, np.asarray(chain.axes, float))
    revolute = np.asarray([t == "revolute" for t in chain.joint_types])[:, None]
    omega = jnp.where(revolute, z, 0.0)
    return jnp.concatenate([omega, jnp.where(revolute, jnp.cross(positions, z), z)], axis=1)


def inertia_apply(pi, motion):
    """``I V`` for parameters ``pi`` (``(..., 10)``) and motions ``V = [omega; v]``
    (``(..., 6)``): ``[I_o omega + h x v; m v - h x omega]``, from the 10 entries without
    forming the 6 x 6 spatial inertia ``[[I_o, S(h)], [S(h)^T, m 1]]``. Linear in both."""
    mass, h = pi[..., 0:1], pi[..., 1:4]
    ixx, ixy, iyy, ixz, iyz, izz = (pi[..., i] for i in range(4, 10))
    omega, v = motion[..., :3], motion[..., 3:]
    wx, wy, wz = omega[..., 0], omega[..., 1], omega[..., 2]
    rotational = jnp.stack(
        [
            ixx * wx + ixy * wy + ixz * wz,
            ixy * wx + iyy * wy + iyz * wz,
            ixz * wx + iyz * wy + izz * wz,
        ],
        axis=-1,
    )
    return jnp.concatenate(
        [rotational + jnp.cross(h, v), mass * v - jnp.cross(h, omega)], axis=-1
    )


def to_base(bodies, rotations, positions):
    """`transform` of each body's parameters (``(k, 10)``) by its pose, batched over the
    bodies, the six entries of the rotational inertia alone: with ``c = R h``,
    ``I_B = R I_o R^T + (m p.p + 2 p.c) 1 - m p p^T - c p^T - p c^T``."""
    mass, h = bodies[:, 0], bodies[:, 1:4]
    p = positions
    c = _mv(rotations, h)
    rotated = _mm(rotations, jax.vmap(rotational_inertia)(bodies))  # R I_o
    trace = mass * jnp.sum(p * p, -1) + 2 * jnp.sum(p * c, -1)
    entries = []
    for i, j in ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)):
        value = jnp.sum(rotated[:, i] * rotations[:, j], -1)  # (R I_o R^T)_ij
        value = value - mass * p[:, i] * p[:, j] - c[:, i] * p[:, j] - p[:, i] * c[:, j]
        entries.append(value + trace if i == j else value)
    first = c + mass[:, None] * p
    return jnp.concatenate([mass[:, None], first, jnp.stack(entries, axis=-1)], axis=-1)


def base_frame(chain: Chain, q, bodies):
    """``(s, pi_0)``: the ``(k, 6)`` joint axes and the ``(k, 10)`` body parameters about
    the base origin in base axes (`transform` with the body poses)."""
    rotations, positions = body_poses(chain, q)
    axes = motion_axes(chain, rotations, positions)
    return axes, to_base(bodies, rotations, positions)


def mass_matrix(chain: Chain, q, bodies):
    """``M(q)`` by the composite-rigid-body algorithm in ``O(k^2)`` (module docstring);
    `bodies` is the ``(k, 10)`` array of body parameters in body frames. Linear in
    `bodies` (A.4)."""
    axes, base = base_frame(chain, q, bodies)
    composite = inertia_apply(_reverse_cumsum(base), axes)  # F_j = C_j s_j
    pairs = jnp.sum(axes[:, None, :] * composite[None, :, :], axis=-1)  # s_i^T C_j s_j
    index = np.arange(chain.dof)
    return jnp.where(index[:, None] <= index[None, :], pairs, pairs.T)


def _motion_cross(a, b):
    """``a x b`` of motions (Featherstone's ``crm``): ``[wa x wb; wa x vb + va x wb]``."""
    wa, va, wb, vb = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return jnp.concatenate([jnp.cross(wa, wb), jnp.cross(wa, vb) + jnp.cross(va, wb)], -1)


def _force_cross(a, f):
    """``a x* f`` of a motion and a force (``crf``): ``[wa x n + va x f; wa x f]``."""
    wa, va, n, force = a[..., :3], a[..., 3:], f[..., :3], f[..., 3:]
    return jnp.concatenate([jnp.cross(wa, n) + jnp.cross(va, force), jnp.cross(wa, force)], -1)


def _action(axes, base, v):
    velocities = _cumsum(axes * v[:, None])  # V_b
    momenta = inertia_apply(base, velocities)  # f_b = I_b V_b
    return velocities, momenta, jnp.sum(axes * _reverse_cumsum(momenta), axis=1)


def mass_action(chain: Chain, q, v, bodies):
    """``M(q) v`` in ``O(k)`` by the velocity recursion of the module docstring
    (Featherstone Sec. 5.3), without forming ``M``; linear in `v` and in `bodies`.

    Its derivative along ``q'`` (``M'[q'] v``, which the laws and the plant need) is the
    recursion's own tangent, written out rather than left to autodiff of the kinematics:
    with ``U_b = sum_{j<=b} s_j q'_j`` the body velocities along ``q'``, every base-frame
    quantity fixed in body ``b`` moves as ``d s_i = U_i x s_i`` and
    ``d I_b = U_b x* I_b - I_b U_b x`` (Featherstone Sec. 2.9, 2.13), so

        d V_b = sum_{j<=b} (U_j x s_j) v_j,   d f_b = U_b x* f_b + I_b (d V_b - U_b x V_b),
        d (M v)_i = (U_i x s_i)^T F_i + s_i^T sum_{b>=i} d f_b.
    """
    return _mass_action_fn(chain)(q, v, bodies)


def _mass_action_fn(chain: Chain):
    @jax.custom_jvp
    def action(q, v, bodies):
        axes, base = base_frame(chain, q, bodies)
        return _action(axes, base, v)[2]

    @action.defjvp
    def action_jvp(primals, tangents):
        q, v, bodies = primals
        dq, dv, dbodies = tangents
        rotations, positions = body_poses(chain, q)
        axes = motion_axes(chain, rotations, positions)
        base = to_base(bodies, rotations, positions)
        velocities, momenta, out = _action(axes, base, v)
        # M dv + M(dbodies) v: the linear parts; then M'[dq] v.
        d_velocities = _cumsum(axes * dv[:, None])
        d_base = to_base(dbodies, rotations, positions)
        d_momenta = inertia_apply(base, d_velocities) + inertia_apply(d_base, velocities)
        moving = _cumsum(axes * dq[:, None])  # U_b
        axis_rates = _motion_cross(moving, axes)  # d s_i
        d_velocities = _cumsum(axis_rates * v[:, None])
        d_momenta = (
            d_momenta
            + _force_cross(moving, momenta)
            + inertia_apply(base, d_velocities - _motion_cross(moving, velocities))
        )
        tangent = jnp.sum(axis_rates * _reverse_cumsum(momenta), axis=1) + jnp.sum(
            axes * _reverse_cumsum(d_momenta), axis=1
        )
        return out, tangent

    return action


def potential(chain: Chain, q, bodies):
    """``V(q) = -g^T sum_b (m_b p_b + R_b (m c)_b)``: gravity on every moving body.

    Its gradient ``rho = dV/dq`` (what autodiff of ``V`` would give) is written out, so the
    kinematics are never differentiated: joint ``i`` moving along ``s_i`` moves the bodies
    ``b >= i`` rigidly, so ``rho_i = s_i^T C_i a_g`` with the composite inertia ``C_i``
    and the base acceleration ``a_g = [0; -g]`` (the gravity term of the recursive
    Newton-Euler algorithm, Featherstone Sec. 5.3)."""
    return _potential_fn(chain)(q, bodies)


def _potential_value(chain: Chain, rotations, positions, bodies):
    first_moments = bodies[:, 0:1] * positions + _mv(rotations, bodies[:, 1:4])
    return -jnp.sum(first_moments * np.asarray(chain.gravity, float))


def _potential_fn(chain: Chain):
    @jax.custom_jvp
    def energy(q, bodies):
        return _potential_value(chain, *body_poses(chain, q), bodies)

    @energy.defjvp
    def energy_jvp(primals, tangents):
        q, bodies = primals
        dq, dbodies = tangents
        rotations, positions = body_poses(chain, q)
        axes = motion_axes(chain, rotations, positions)
        base = to_base(bodies, rotations, positions)
        lifted = np.concatenate([np.zeros(3), -np.asarray(chain.gravity, float)])
        rho = jnp.sum(axes * inertia_apply(_reverse_cumsum(base), lifted), axis=1)
        value = _potential_value(chain, rotations, positions, bodies)
        return value, rho @ dq + _potential_value(chain, rotations, positions, dbodies)

    return energy
