"""The 10 standard inertial parameters of a rigid body, and payloads stated in them.

A body with mass ``m``, centre of mass ``c`` and rotational inertia ``I_o`` about its frame
origin (in its own axes) is described by

    pi = (m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz)

in Pinocchio's ``Inertia.toDynamicParameters()`` order (METHOD.md, "Inertial parameters").
The spatial inertia, the kinetic energy and the potential energy are linear in ``pi``, so
``M(q)`` and ``rho(q)`` are affine in every such parameter (assumption A.4, eq. (25)).

Moving ``pi`` to another frame is linear too: with ``T_BL = (R, p)`` the pose of frame L in
frame B and ``h = m c`` the first moment,

    m_B = m,   h_B = R h + m p,
    I_B = R I_o R^T + m S(p)^T S(p) + S(p)^T S(R h) + S(R h)^T S(p)

(parallel-axis theorem; ``S(a)^T S(b) = (a . b) 1 - b a^T``). `transform` implements it; the
same function maps a link's parameters into its body frame at build time (a constant
10 x 10 matrix) and a body's parameters into the base frame at run time (with the pose).
"""

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

#: Suffixes of the 10 parameters, in ``toDynamicParameters()`` order.
INERTIAL_NAMES = ("m", "mcx", "mcy", "mcz", "ixx", "ixy", "iyy", "ixz", "iyz", "izz")
"""The 10 inertial parameters of a body, in Pinocchio's ``toDynamicParameters`` order,
about the body frame: ``m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz``.
"""


def parameter_names(body: str) -> tuple[str, ...]:
    """The 10 parameter names of one body, in `INERTIAL_NAMES` order.

    **Arguments:**

    - `body`: the link or payload name.

    **Returns:** ``("<body>.m", "<body>.mcx", ..., "<body>.izz")``.
    """
    return tuple(f"{body}.{n}" for n in INERTIAL_NAMES)


def _xp(*arrays):
    """numpy for numpy inputs (build time, no dispatch cost), jax.numpy otherwise."""
    return np if all(isinstance(a, np.ndarray | float | int) for a in arrays) else jnp


def _gram(a, b):
    """``S(a)^T S(b) = (a . b) 1 - b a^T``."""
    xp = _xp(a, b)
    return xp.dot(a, b) * xp.eye(3, dtype=xp.result_type(a, b)) - xp.outer(b, a)


def rotational_inertia(pi):
    """The symmetric 3 x 3 ``I_o`` held in entries 4..9 of ``pi``."""
    ixx, ixy, iyy, ixz, iyz, izz = (pi[i] for i in range(4, 10))
    xp = _xp(pi)
    return xp.stack(
        [xp.stack([ixx, ixy, ixz]), xp.stack([ixy, iyy, iyz]), xp.stack([ixz, iyz, izz])]
    )


def pack(mass, first_moment, inertia):
    """``(m, h, I_o) -> pi``, the inverse of ``(pi[0], pi[1:4], rotational_inertia(pi))``."""
    xp = _xp(mass, first_moment, inertia)
    return xp.stack(
        [
            mass,
            first_moment[0],
            first_moment[1],
            first_moment[2],
            inertia[0, 0],
            inertia[0, 1],
            inertia[1, 1],
            inertia[0, 2],
            inertia[1, 2],
            inertia[2, 2],
        ]
    )


def transform(pi, rotation, translation):
    """The parameters of the same body about the origin and in the axes of frame B, given
    ``pi`` about frame L and the pose of L in B. Linear in ``pi`` (so A.4 survives); works
    on numpy (build time) and JAX arrays.

    **Arguments:**

    - `pi`: the 10 parameters about frame L.
    - `rotation`: ``(3, 3)``, the axes of L in B.
    - `translation`: ``(3,)``, the origin of L in B.

    **Returns:** the 10 parameters about frame B.
    """
    mass, h = pi[0], pi[1:4]
    rh = rotation @ h
    inertia = (
        rotation @ rotational_inertia(pi) @ rotation.T
        + mass * _gram(translation, translation)
        + _gram(translation, rh)
        + _gram(rh, translation)
    )
    return pack(mass, rh + mass * translation, inertia)


def transform_matrix(pose: np.ndarray) -> np.ndarray:
    """The constant 10 x 10 matrix of `transform` for a 4 x 4 pose (build time, numpy)."""
    pose = np.asarray(pose, float)
    basis = np.eye(10)
    return np.stack([transform(e, pose[:3, :3], pose[:3, 3]) for e in basis], axis=1)


def _inertia_matrix(inertia) -> np.ndarray:
    """A 3 x 3 inertia from a matrix or its six values ``(ixx, ixy, iyy, ixz, iyz, izz)``."""
    inertia = np.asarray(inertia, float)
    if inertia.shape == (6,):
        ixx, ixy, iyy, ixz, iyz, izz = inertia
        inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return inertia


def rigid_body_problem(inertia) -> str | None:
    """Why the symmetric 3 x 3 `inertia` cannot be a rigid body's, or ``None`` if it can.

    A mass distribution has principal moments ``I_1, I_2, I_3 >= 0`` with each at most the
    sum of the other two (``I_x + I_y - I_z = 2 int z^2 dm``, in any axes); a mass matrix
    can stay positive definite without it, so `Payload` and the links of a URDF check it.
    The triangle inequality allows a relative rounding of 1e-6, as URDF files print
    inertias to a few digits (a thin disc or rod sits on its boundary).
    """
    moments = np.linalg.eigvalsh(np.asarray(inertia, float))
    scale = float(np.max(np.abs(moments)))
    if moments[0] < -1e-12 * scale:
        return "must be positive semidefinite (a rigid body's)"
    if moments[0] + moments[1] < moments[2] - 1e-6 * scale:
        return (
            "must satisfy the triangle inequality of a rigid body's principal moments (each at "
            f"most the sum of the other two; they are {moments.tolist()})"
        )
    return None


def body_problem(pi) -> str | None:
    """Why the 10 inertial parameters `pi` (about the body frame) cannot be a rigid
    body's, or ``None`` if they may: a negative mass, or a rotational inertia about the
    frame's origin that `rigid_body_problem` refuses (a rigid body's is one about any
    point). Conditions that hold for every body, so a value that moves the centre of mass
    (``<link>.m`` alone, say) is not refused."""
    pi = np.asarray(pi, float)
    if pi[0] < 0:
        return f"its mass must be >= 0, got {pi[0]:g}"
    problem = rigid_body_problem(rotational_inertia(pi))
    return None if problem is None else f"its inertia about the frame's origin {problem}"


def from_com(mass: float, com: Sequence[float], inertia_com=None, rotation=None) -> np.ndarray:
    """The 10 inertial parameters ``pi`` of a body (Pinocchio's ``toDynamicParameters``
    order, about the body frame origin).

    **Arguments:**

    - `mass`: kg, non-negative.
    - `com`: the centre of mass in the body frame (m).
    - `inertia_com`: rotational inertia about the centre of mass (3 x 3, or the six values
      ``(ixx, ixy, iyy, ixz, iyz, izz)``); ``None``: a point mass.
    - `rotation`: the axes of `inertia_com` relative to the body frame (URDF
      ``<inertial><origin rpy>``; identity by default).

    **Returns:** ``pi``, a numpy array of shape ``(10,)``.

    **Raises:** `ValueError` for a mass that is not a finite number >= 0, a `com` that is
    not 3 finite numbers, or an inertia or rotation of the wrong shape or not finite.
    """
    com = np.asarray(com, float)
    if com.shape != (3,) or not np.all(np.isfinite(com)):
        raise ValueError(f"`com` must be 3 finite numbers (m), got {com.tolist()}.")
    if inertia_com is None:
        inertia_com = np.zeros((3, 3))
    inertia_com = _inertia_matrix(inertia_com)
    if inertia_com.shape != (3, 3):
        raise ValueError(
            f"`inertia` must be a 3 x 3 matrix or (ixx, ixy, iyy, ixz, iyz, izz), got shape "
            f"{inertia_com.shape}."
        )
    if not np.all(np.isfinite(inertia_com)):
        raise ValueError(f"`inertia` must be finite, got {inertia_com.tolist()}.")
    kind = np.asarray(mass).dtype
    real = np.issubdtype(kind, np.integer) or np.issubdtype(kind, np.floating)
    if not (np.ndim(mass) == 0 and real and 0 <= float(mass) < np.inf):
        raise ValueError(f"`mass` must be a finite number >= 0, got {mass!r}.")
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, float)
    if rotation.shape != (3, 3):
        raise ValueError(f"`rotation` must be a 3 x 3 matrix, got shape {rotation.shape}.")
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = com
    at_com = pack(float(mass), np.zeros(3), inertia_com)
    return transform_matrix(pose) @ at_com


def pose_from_xyz_rpy(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The 4 x 4 pose of URDF ``<origin xyz rpy>``: ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    **Arguments:**

    - `xyz`: the translation (m).
    - `rpy`: roll, pitch, yaw (rad).

    **Returns:** a numpy array of shape ``(4, 4)``.
    """
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rot_x = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    rot_y = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rot_z = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rot_z @ rot_y @ rot_x
    pose[:3, 3] = xyz
    return pose


@dataclasses.dataclass(frozen=True)
class Payload:
    """A rigid payload attached to a link (a tool, a grasped object), stated in the 10
    inertial parameters of its own frame.

    **Arguments:**

    - `frame`: the URDF link it is fixed to (e.g. the Panda flange ``"panda_link8"``).
    - `mass`: kg.
    - `com`: its centre of mass in the payload frame (m).
    - `inertia`: rotational inertia about its centre of mass, payload axes (3 x 3 or
      ``(ixx, ixy, iyy, ixz, iyz, izz)``); ``None``: a point mass.
    - `origin`: the 4 x 4 pose of the payload frame in `frame` (identity by default); see
      `pose_from_xyz_rpy`.
    - `name`: the prefix of its parameter names, ``"<name>.m"``, ``"<name>.mcx"``, ...

    Its parameters are its own (``payload.m`` ...), added to the body of `frame` through a
    constant linear map, so they stay affine (A.4); a payload on the last body is then
    collinear with that body's own parameters (see `identifiability`).

    **Raises:** `ValueError` for a `frame` or `name` that is not a non-empty string, a
    `mass` that is not a finite number >= 0, a `com` that is not 3 finite numbers, an
    `inertia` of the wrong shape, not finite or not a rigid body's (`rigid_body_problem`),
    or an `origin` that is not a finite 4 x 4 pose.
    """

    frame: str
    mass: float
    com: Sequence[float] = (0.0, 0.0, 0.0)
    inertia: Sequence[float] | np.ndarray | None = None
    origin: np.ndarray | None = None
    name: str = "payload"

    def __post_init__(self):
        for label in ("frame", "name"):
            value = getattr(self, label)
            if not (isinstance(value, str) and value):
                raise ValueError(f"`{label}` must be a non-empty string, got {value!r}.")
        self.parameters()  # the mass, com and inertia, checked by `from_com`
        if self.inertia is not None:
            # the symmetric inertia of the upper triangle, the entries `pack` keeps
            inertia = rotational_inertia(pack(0.0, np.zeros(3), _inertia_matrix(self.inertia)))
            problem = rigid_body_problem(inertia)
            if problem:
                raise ValueError(f"`inertia` {problem}, got {inertia.tolist()}.")
        if self.origin is not None:
            origin = np.asarray(self.origin, float)
            if origin.shape != (4, 4) or not np.all(np.isfinite(origin)):
                raise ValueError(
                    f"`origin` must be a finite 4 x 4 pose (see pose_from_xyz_rpy), got "
                    f"shape {origin.shape}."
                )

    def parameters(self) -> np.ndarray:
        """``pi`` about the payload frame (the values its names default to)."""
        return from_com(self.mass, self.com, self.inertia)

    def pose(self) -> np.ndarray:
        return np.eye(4) if self.origin is None else np.asarray(self.origin, float)


@dataclasses.dataclass(frozen=True)
class Friction:
    """Joint friction, per joint ``j`` (in chain order, 1-based parameter names)::

        tau_friction_j = d_j q'_j + fc_j tanh(q'_j / smoothing)

    written in the PH form ``D(q, q') q'`` with the diagonal, positive semidefinite

        D(q, q') = diag(d_j + fc_j phi(q'_j)),   phi(v) = tanh(v / eps) / v,

    ``phi`` being even, smooth and positive (``phi(0) = 1 / eps``), so ``D >= 0`` when
    ``d_j, fc_j >= 0``: the friction only dissipates, and (38) holds with this ``D``. It is
    linear in ``d_j`` (names ``d1..dk``) and ``fc_j`` (``fc1..fck``), so A.4 holds. The
    tanh is a smoothed Coulomb law: exact Coulomb friction (a sign function) has no
    ``D(q, q')`` that is finite at ``q' = 0``.

    **Arguments:**

    - `viscous`: ``d_j`` (N m s/rad or N s/m): one value for all joints, a sequence, or a
      ``{joint_name: value}`` mapping (others 0).
    - `coulomb`: ``fc_j`` (N m or N), same forms; ``None``: no Coulomb term (and no ``fc``
      parameters).
    - `smoothing`: ``eps`` (rad/s or m/s).
    """

    viscous: float | Sequence[float] | dict = 0.0
    coulomb: float | Sequence[float] | dict | None = None
    smoothing: float = 1e-2
