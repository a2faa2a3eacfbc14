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
kinematics; second derivatives are autodiff of those rules.

The adaptive laws need one derivative in the parameters, ``Delta^T ybar`` of (34): the
gradient in ``pi`` of a scalar built from ``x^T M y``, ``x^T M'[u] y`` and ``x^T rho``.
Each is a sum over bodies of ``A_b^T I_b B_b`` for base-frame motions ``A_b, B_b``, and
``A^T I(pi) B`` is linear in ``pi`` with an explicit gradient (`bilinear_covector`), so
`inertia_covector` writes the whole gradient as ``O(k)`` products with no reverse pass:

    x^T M y      = sum_b X_b^T I_b Y_b,                       X_b = sum_{i<=b} s_i x_i,
    x^T M'[u] y  = sum_b G_b(u, x)^T I_b Y_b + G_b(u, y)^T I_b X_b,
                   G_b(u, x) = sum_{i<=b} u_i X_i x s_i,
    x^T rho      = sum_b X_b^T I_b a_g

(the second from ``d s_i = U_i x s_i``, ``d I_b = U_b x* I_b - I_b U_b x`` as in
`mass_action`; summing by parts over the chain leaves one motion cross product per
joint).
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._parameters import rotational_inertia
from ._traced_chain import (
    constant_part as _constant_part,
    gravity_vector as _gravity,
    lifted_gravity as _lifted_gravity,
    traced_part as _traced_part,
    with_traced as _with_traced,
)
from ._urdf import Chain, skew_matrix

# Small products as multiplies and sums, not ``dot``: under ``vmap`` a batched 3 x 3 ``dot``
# is one XLA:CPU kernel call each, where elementwise code fuses with its neighbours (as
# `phadapt._systems.matvec`). Sums along the chain are unrolled adds (``k`` is static).


def _add(terms):
    """The sum of a list of arrays, as chained adds (``k`` or 3 terms: unrolled)."""
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total


def _sum_last(x):
    """``x.sum(-1)`` as unrolled adds: a reduction of 3 to 7 numbers per member is its own
    kernel under vmap (XLA:CPU hands it to YNNPACK), unrolled it fuses with its neighbours."""
    return _add([x[..., i] for i in range(x.shape[-1])])


def _cross(a, b):
    """``a x b`` along the last axis. ``jnp.cross`` stacks the components first and moves
    the axis last, a transpose that under ``vmap`` is a copy of each operand."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _mm(a, b):
    """``a @ b`` for (batches of) small matrices."""
    return _add([a[..., :, j, None] * b[..., None, j, :] for j in range(a.shape[-1])])


def _mv(a, x):
    """``a @ x`` for (batches of) small matrices."""
    return _sum_last(a * x[..., None, :])


def _cumsum(x):
    """``sum_{j <= i} x_j`` along the chain (axis 0), unrolled (XLA:CPU's cumulative sum is
    a reduce-window, its own kernel)."""
    sums = [x[0]]
    for j in range(1, x.shape[0]):
        sums.append(sums[-1] + x[j])
    return jnp.stack(sums)


def _reverse_cumsum(x):
    """``sum_{j >= i} x_j`` along the chain (axis 0), unrolled."""
    sums = [x[-1]]
    for j in range(x.shape[0] - 2, -1, -1):
        sums.append(sums[-1] + x[j])
    return jnp.stack(sums[::-1])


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
        if chain.offsets is not None:  # link lengths that are parameters
            offset = chain.offsets[j]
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
    q = jnp.asarray(q)
    if q.shape != (chain.dof,):  # JAX would clamp an index past the end, not raise
        raise ValueError(f"`q` must have shape ({chain.dof},), got {q.shape}.")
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
    return jnp.concatenate([omega, jnp.where(revolute, _cross(positions, z), z)], axis=1)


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
    return jnp.concatenate([rotational + _cross(h, v), mass * v - _cross(h, omega)], axis=-1)


def to_base(bodies, rotations, positions):
    """`transform` of each body's parameters (``(k, 10)``) by its pose, batched over the
    bodies, the six entries of the rotational inertia alone: with ``c = R h``,
    ``I_B = R I_o R^T + (m p.p + 2 p.c) 1 - m p p^T - c p^T - p c^T``."""
    mass, h = bodies[:, 0], bodies[:, 1:4]
    p = positions
    c = _mv(rotations, h)
    rotated = _mm(rotations, jax.vmap(rotational_inertia)(bodies))  # R I_o
    trace = mass * _sum_last(p * p) + 2 * _sum_last(p * c)
    entries = []
    for i, j in ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)):
        value = _sum_last(rotated[:, i] * rotations[:, j])  # (R I_o R^T)_ij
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
    pairs = _sum_last(axes[:, None, :] * composite[None, :, :])  # s_i^T C_j s_j
    index = np.arange(chain.dof)
    return jnp.where(index[:, None] <= index[None, :], pairs, pairs.T)


def _motion_cross(a, b):
    """``a x b`` of motions (Featherstone's ``crm``): ``[wa x wb; wa x vb + va x wb]``."""
    wa, va, wb, vb = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return jnp.concatenate([_cross(wa, wb), _cross(wa, vb) + _cross(va, wb)], -1)


def _force_cross(a, f):
    """``a x* f`` of a motion and a force (``crf``): ``[wa x n + va x f; wa x f]``."""
    wa, va, n, force = a[..., :3], a[..., 3:], f[..., :3], f[..., 3:]
    return jnp.concatenate([_cross(wa, n) + _cross(va, force), _cross(wa, force)], -1)


def _action(axes, base, v):
    velocities = _cumsum(axes * v[:, None])  # V_b
    momenta = inertia_apply(base, velocities)  # f_b = I_b V_b
    return velocities, momenta, _sum_last(axes * _reverse_cumsum(momenta))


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
    return _mass_action_fn(_constant_part(chain))(q, v, bodies, _traced_part(chain))


def _zero(tangent) -> bool:
    return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


def _mass_action_fn(constant: Chain):
    @jax.custom_jvp
    def action(q, v, bodies, traced):
        axes, base = base_frame(_with_traced(constant, traced), q, bodies)
        return _action(axes, base, v)[2]

    def action_jvp(primals, tangents):
        # Symbolic zeros: a tangent nobody asked for (``dv``, ``dbodies`` in the laws'
        # ``M'[u] w``, ``dq`` in ``M dv``) costs nothing.
        q, v, bodies, traced = primals
        dq, dv, dbodies, _ = tangents
        chain = _with_traced(constant, traced)
        rotations, positions = body_poses(chain, q)
        axes = motion_axes(chain, rotations, positions)
        base = to_base(bodies, rotations, positions)
        velocities, momenta, out = _action(axes, base, v)
        tangent = jnp.zeros_like(out)
        d_momenta = jnp.zeros_like(momenta)
        if not _zero(dv):  # M dv
            d_momenta = d_momenta + inertia_apply(base, _cumsum(axes * dv[:, None]))
        if not _zero(dbodies):  # M(dbodies) v
            d_momenta = d_momenta + inertia_apply(
                to_base(dbodies, rotations, positions), velocities
            )
        if not _zero(dq):  # M'[dq] v
            moving = _cumsum(axes * dq[:, None])  # U_b
            axis_rates = _motion_cross(moving, axes)  # d s_i
            d_velocities = _cumsum(axis_rates * v[:, None])
            d_momenta = (
                d_momenta
                + _force_cross(moving, momenta)
                + inertia_apply(base, d_velocities - _motion_cross(moving, velocities))
            )
            tangent = tangent + _sum_last(axis_rates * _reverse_cumsum(momenta))
        tangent = tangent + _sum_last(axes * _reverse_cumsum(d_momenta))
        return out, tangent

    action.defjvp(action_jvp, symbolic_zeros=True)
    return action


def mass_form_gradient(chain: Chain, q, x, y, bodies):
    """``d/dq (x^T M(q) y)`` in ``O(k)``, the transpose of `mass_action`'s tangent written
    out: joint ``i`` moves the bodies ``b >= i`` along ``s_i``, so (``d s_j = s_i x s_j``
    for ``j > i``, ``d I_b = s_i x* I_b - I_b s_i x``, summed by parts)

        d/dq_i (x^T M y) = (X_i x s_i)^T F^y_i + (Y_i x s_i)^T F^x_i,

    with body velocities ``X_b = sum_{j<=b} s_j x_j`` and composite momenta
    ``F^x_i = sum_{b>=i} I_b X_b`` (and the same for ``y``)."""
    axes, base = base_frame(chain, q, bodies)
    x_velocities, x_momenta, _ = _action(axes, base, x)
    y_velocities, y_momenta, _ = _action(axes, base, y)
    return _sum_last(
        _motion_cross(x_velocities, axes) * _reverse_cumsum(y_momenta)
    ) + _sum_last(_motion_cross(y_velocities, axes) * _reverse_cumsum(x_momenta))


def inertial_torque(chain: Chain, q, a, u, w, bodies):
    """``M(q) a + M'[u] w - 1/2 d/dq (u^T M(q) u) + rho(q)`` in one ``O(k)`` recursion: the
    model terms of the tracking input (30) (``a = q_d''``, ``u = q_d'``, ``w = (q_d' + y)/2``).

    The three products share the body velocities ``U_b = sum_{i<=b} s_i u_i`` and the axis
    rates ``r_i = U_i x s_i``. With ``W_b``, ``A_b`` the body velocities of ``w`` and
    ``a`` and ``a_g = [0; -g]``, `mass_action`'s tangent, `mass_form_gradient` at
    ``x = y = u`` and `potential`'s gradient add up to (every term linear in the body
    inertias, so the momenta are summed before they are accumulated along the chain)

        tau_i = s_i^T sum_{b>=i} [I_b (A_b + a_g + dW_b - U_b x W_b) + U_b x* I_b W_b]
              + r_i^T sum_{b>=i} I_b (W_b - U_b),        dW_b = sum_{j<=b} r_j w_j,

    with three inertia products per body where the separate products take six."""
    axes, base = base_frame(chain, q, bodies)
    moving = _cumsum(axes * u[:, None])  # U_b
    axis_rates = _motion_cross(moving, axes)  # r_i
    velocities = _cumsum(axes * w[:, None])  # W_b
    lifted = _lifted_gravity(chain)
    accelerations = (
        _cumsum(axes * a[:, None])
        + lifted
        + _cumsum(axis_rates * w[:, None])
        - _motion_cross(moving, velocities)
    )
    along_axes = inertia_apply(base, accelerations) + _force_cross(
        moving, inertia_apply(base, velocities)
    )
    along_rates = inertia_apply(base, velocities - moving)
    return _sum_last(axes * _reverse_cumsum(along_axes)) + _sum_last(
        axis_rates * _reverse_cumsum(along_rates)
    )


def bilinear_covector(a, b):
    """The gradient in ``pi`` (``(..., 10)``, base frame) of ``a^T I(pi) b`` for motions
    `a`, `b` (``(..., 6)``), `inertia_apply`'s bilinear form: symmetric in `a` and `b`,
    ``bilinear_covector(a, b) . pi = a . inertia_apply(pi, b)``."""
    wa, va, wb, vb = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    mass = _sum_last(va * vb)[..., None]
    first = _cross(va, wb) - _cross(wa, vb)
    rotational = jnp.stack(
        [
            wa[..., 0] * wb[..., 0],
            wa[..., 0] * wb[..., 1] + wa[..., 1] * wb[..., 0],
            wa[..., 1] * wb[..., 1],
            wa[..., 0] * wb[..., 2] + wa[..., 2] * wb[..., 0],
            wa[..., 1] * wb[..., 2] + wa[..., 2] * wb[..., 1],
            wa[..., 2] * wb[..., 2],
        ],
        axis=-1,
    )
    return jnp.concatenate([mass, first, rotational], axis=-1)


def inertia_covector(chain: Chain, q, products=(), rates=(), gravity=None):
    """The gradient in the ``(k, 10)`` body parameters (body frames, as `mass_matrix`
    takes them) of

        sum_{(x, y) in products} x^T M(q) y + sum_{(x, u, y) in rates} x^T M'[u] y
            + gravity^T rho(q)

    written out over the bodies (module docstring), ``O(k)`` per term: what
    ``jax.grad`` of that scalar in `bodies` gives, without a reverse pass through the
    recursions. ``M'[u]`` is the derivative of ``M(q)`` along ``u``; `gravity` may be
    ``None`` (no potential term)."""
    rotations, positions = body_poses(chain, q)
    axes = motion_axes(chain, rotations, positions)
    cache = {}

    def velocities(v):  # X_b = sum_{i<=b} s_i x_i, once per distinct vector
        if id(v) not in cache:
            cache[id(v)] = (v, _cumsum(axes * v[:, None]))
        return cache[id(v)][1]

    def swept(u, v):  # G_b(u, v) = sum_{i<=b} u_i V_i x s_i
        return _cumsum(_motion_cross(velocities(v), axes) * u[:, None])

    covector = jnp.zeros((chain.dof, 10), q.dtype)
    for x, y in products:
        covector = covector + bilinear_covector(velocities(x), velocities(y))
    for x, u, y in rates:
        covector = (
            covector
            + bilinear_covector(swept(u, x), velocities(y))
            + bilinear_covector(swept(u, y), velocities(x))
        )
    if gravity is not None:
        lifted = _lifted_gravity(chain)
        covector = covector + bilinear_covector(velocities(gravity), lifted)
    return from_base_covector(covector, rotations, positions)


def from_base_covector(covector, rotations, positions):
    """The transpose of `to_base`: a gradient in the base-frame parameters (``(k, 10)``)
    as one in the body parameters. With ``W`` the symmetric matrix of the rotational
    entries (``W_xy`` half the ``I_xy`` entry) and ``(R, p)`` the body pose,

        m: k_m + k_h . p + tr(W) p.p - p^T W p,   h: R^T (k_h + 2 tr(W) p - 2 W p),
        I_o: R^T W R  (off-diagonal entries doubled),

    from ``<W, I_B>`` with ``I_B`` of `to_base` (``c = R h``)."""
    k_m, k_h, k_i = covector[:, 0], covector[:, 1:4], covector[:, 4:]
    xx, xy, yy, xz, yz, zz = (k_i[:, i] for i in range(6))
    w = jnp.stack(
        [
            jnp.stack([xx, 0.5 * xy, 0.5 * xz], -1),
            jnp.stack([0.5 * xy, yy, 0.5 * yz], -1),
            jnp.stack([0.5 * xz, 0.5 * yz, zz], -1),
        ],
        -2,
    )
    p = positions
    trace = (xx + yy + zz)[:, None]
    wp = _mv(w, p)
    transposed = jnp.swapaxes(rotations, -1, -2)
    mass = k_m + _sum_last(k_h * p) + trace[:, 0] * _sum_last(p * p) - _sum_last(p * wp)
    first = _mv(transposed, k_h + 2.0 * trace * p - 2.0 * wp)
    body = _mm(_mm(transposed, w), rotations)
    rotational = jnp.stack(
        [
            body[:, 0, 0],
            2.0 * body[:, 0, 1],
            body[:, 1, 1],
            2.0 * body[:, 0, 2],
            2.0 * body[:, 1, 2],
            body[:, 2, 2],
        ],
        -1,
    )
    return jnp.concatenate([mass[:, None], first, rotational], -1)


def potential(chain: Chain, q, bodies):
    """``V(q) = -g^T sum_b (m_b p_b + R_b (m c)_b)``: gravity on every moving body.

    Its gradient ``rho = dV/dq`` (what autodiff of ``V`` would give) is written out, so the
    kinematics are never differentiated: joint ``i`` moving along ``s_i`` moves the bodies
    ``b >= i`` rigidly, so ``rho_i = s_i^T C_i a_g`` with the composite inertia ``C_i``
    and the base acceleration ``a_g = [0; -g]`` (the gravity term of the recursive
    Newton-Euler algorithm, Featherstone Sec. 5.3)."""
    return _potential_fn(_constant_part(chain))(q, bodies, _traced_part(chain))


def _potential_value(chain: Chain, rotations, positions, bodies):
    first_moments = bodies[:, 0:1] * positions + _mv(rotations, bodies[:, 1:4])
    return -jnp.sum(first_moments * _gravity(chain))


def _potential_fn(constant: Chain):
    @jax.custom_jvp
    def energy(q, bodies, traced):
        chain = _with_traced(constant, traced)
        return _potential_value(chain, *body_poses(chain, q), bodies)

    @energy.defjvp
    def energy_jvp(primals, tangents):
        q, bodies, traced = primals
        dq, dbodies, _ = tangents
        chain = _with_traced(constant, traced)
        rotations, positions = body_poses(chain, q)
        axes = motion_axes(chain, rotations, positions)
        base = to_base(bodies, rotations, positions)
        lifted = _lifted_gravity(chain)
        rho = _sum_last(axes * inertia_apply(_reverse_cumsum(base), lifted))
        value = _potential_value(chain, rotations, positions, bodies)
        return value, rho @ dq + _potential_value(chain, rotations, positions, dbodies)

    return energy
