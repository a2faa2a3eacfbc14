"""URDF to a static serial kinematic chain (build time, numpy only).

Parser: `yourdfpy <https://github.com/clemense/yourdfpy>`_, loaded with
``build_scene_graph=False, load_meshes=False``. Chosen because it is maintained, pure
Python (lxml), and hands back the URDF's own fields (joint origins, axes, types, limits,
mimic tags, link inertials with their ``<origin>``), so the chain below is built from the
file as written and can be checked independently against Pinocchio's parser (which merges
fixed joints itself and would make the comparison partly circular). Parsing is cheap
beside compiling the model for `MechanicalSystem`'s eager checks (measured in
benchmarks/README.md; docs/robots.md describes the chain).

The reduction, after Featherstone's fixed-joint merging (as in Pinocchio):

- ``revolute``, ``continuous`` (a revolute joint without limits) and ``prismatic`` joints
  are the generalized coordinates, from `base_link` out to `tip_link`;
- ``fixed`` joints, and every joint named in `locked_joints` (held at the stated
  position), merge the child link into the body of its parent;
- links above `base_link` are the fixed base: the chain from the URDF root to `base_link`
  must be fixed (or locked); its pose turns gravity, stated in the root frame, into the
  base frame;
- a movable joint off the base-to-tip path (a second finger, a branch) is not serial:
  lock it.
"""

import dataclasses
import difflib
import io

import numpy as np

from ._parameters import from_com, rigid_body_problem, transform_matrix
from ._validation import URDFError, read_urdf_xml

MOVABLE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}


@dataclasses.dataclass(frozen=True)
class Chain:
    """The static part of a serial robot (Pinocchio's ``Model`` less the inertias' values).

    Bodies are numbered ``0..k-1``: body ``j`` is the child link of movable joint ``j``
    with everything fixed or locked to it; ``-1`` is the base.

    **Fields:**

    - `base_link`, `tip_link`: the ends of the chain.
    - `joint_names`, `joint_types` (``"revolute"`` / ``"prismatic"``): base to tip.
    - `placements`: ``(k, 4, 4)``, the joint frame at ``q_j = 0`` in the parent body frame.
    - `axes`: ``(k, 3)`` unit joint axes in the joint (= child body) frame.
    - `limits`: ``(k, 2)`` joint limits (``-inf, inf`` for continuous joints).
    - `link_names`: the URDF links on moving bodies, which carry inertial parameters.
    - `link_body`: ``(L,)`` the body of each link; `link_maps`: ``(L, 10, 10)`` the constant
      matrices taking a link's parameters into its body frame (`transform`).
    - `link_parameters`: ``(L, 10)`` the URDF values, each in its link frame.
    - `frames`: ``{link: (body, pose in body frame)}`` for every link of the base subtree.
    - `gravity`: ``(3,)`` in the base frame.
    - `offsets`: ``(k, 3)`` joint origins in the parent body frame that replace those of
      `placements` when given (traced values: a built-in chain whose link lengths are
      parameters); ``None`` for a URDF. `gravity` may then be traced too.
    """

    base_link: str
    tip_link: str
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    placements: np.ndarray
    axes: np.ndarray
    limits: np.ndarray
    link_names: tuple[str, ...]
    link_body: np.ndarray
    link_maps: np.ndarray
    link_parameters: np.ndarray
    frames: dict
    gravity: np.ndarray
    offsets: object = None

    @property
    def dof(self) -> int:
        return len(self.joint_names)


def joint_motion(kind: str, axis: np.ndarray, position: float) -> np.ndarray:
    """The 4 x 4 motion of a joint at ``position``: a rotation about, or a translation
    along, the unit `axis`."""
    pose = np.eye(4)
    if kind == "revolute":
        s = skew_matrix(axis)
        pose[:3, :3] = np.eye(3) + np.sin(position) * s + (1 - np.cos(position)) * s @ s
    else:
        pose[:3, 3] = axis * position
    return pose


def skew_matrix(a) -> np.ndarray:
    """The numpy 3 x 3 ``S(a)`` with ``S(a) b = a x b``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _unknown(kind: str, name: str, known) -> ValueError:
    close = difflib.get_close_matches(name, list(known), n=3)
    hint = f" Did you mean {close}?" if close else f" Known: {sorted(known)}."
    return ValueError(f"Unknown {kind} {name!r}.{hint}")


def load_urdf(path):
    """The URDF as a ``yourdfpy.URDF``, without meshes or scene graph.

    The file is parsed strictly and checked first (`read_urdf_xml`): yourdfpy would
    recover a damaged file as a smaller robot, expand entities and default what is missing.

    **Raises:** `URDFError` (a `ValueError`), one line naming the file and the line, for a
    file that is not a well-formed, complete URDF.
    """
    try:
        import yourdfpy
        from lxml import etree
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError(
            'Reading a URDF needs yourdfpy: pip install "phadapt[robots]" (or yourdfpy).'
        ) from error
    checked = etree.tostring(read_urdf_xml(path))
    try:
        return yourdfpy.URDF.load(
            io.BytesIO(checked),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        )
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise URDFError(f"{path}: yourdfpy cannot read it: {error!r}.") from None


def parse_chain(
    robot,
    *,
    base_link: str | None = None,
    tip_link: str | None = None,
    locked_joints=None,
    gravity=(0.0, 0.0, -9.81),
) -> Chain:
    """The serial `Chain` of a parsed URDF.

    **Arguments:**

    - `robot`: a ``yourdfpy.URDF``.
    - `base_link`, `tip_link`, `locked_joints`, `gravity`: as `load_robot`.

    **Returns:** a `Chain`.

    **Raises:** `ValueError` for unknown link or joint names, joint types other than
    revolute, continuous, prismatic and fixed on the modelled part, locked joints that are
    not movable or held at a position that is not a finite number, a `gravity` that is
    not 3 finite numbers, zero joint axes, mimic joints left free, no movable joint
    between base and tip, non-serial trees (without `tip_link`: which leaf links it can
    be), and a moving link whose inertia is not a rigid body's.
    """
    locked = dict(locked_joints or {})
    joints = {j.name: j for j in robot.robot.joints}
    links = {link.name: link for link in robot.robot.links}
    gravity = _finite_vector("gravity", gravity, 3)
    for name in locked:
        if name not in joints:
            raise _unknown("joint in `locked_joints`", name, joints)
        locked[name] = float(_finite_vector(f"locked_joints[{name!r}]", locked[name], None))
        if joints[name].type not in MOVABLE:
            raise ValueError(
                f"`locked_joints[{name!r}]`: a {joints[name].type} joint cannot be locked at "
                "a position; only revolute, continuous and prismatic joints can."
            )
    parent_joint = {j.child: j for j in robot.robot.joints}
    children: dict[str, list] = {}
    for j in robot.robot.joints:
        children.setdefault(j.parent, []).append(j)
    roots = [name for name in links if name not in parent_joint]
    if len(roots) != 1:
        raise ValueError(f"The URDF must have exactly one root link, found {roots}.")
    base_link = roots[0] if base_link is None else base_link
    if base_link not in links:
        raise _unknown("`base_link`", base_link, links)
    root_to_base = _root_to_base(base_link, parent_joint, locked)

    # Walk the subtree of base_link: classify joints, assign bodies.
    order = []  # (joint, kind) in depth-first order
    stack = [base_link]
    while stack:
        link = stack.pop()
        for j in reversed(children.get(link, [])):
            order.append(j)
            stack.append(j.child)
    movable = [j for j in order if j.type in MOVABLE and j.name not in locked]
    for j in order:
        if j.type not in MOVABLE and j.type != "fixed":
            raise ValueError(
                f"Joint {j.name!r} is {j.type}: from_urdf supports revolute, continuous, "
                "prismatic and fixed joints (choose `base_link` below it to leave it out)."
            )
    path_joints = _serial_path(movable, tip_link, base_link, links, parent_joint, order)
    for j in path_joints:
        if j.mimic is not None:
            raise ValueError(
                f"Joint {j.name!r} mimics {j.mimic.joint!r}: mimic joints are not "
                f"independent coordinates; lock it with locked_joints={{{j.name!r}: 0.0}}."
            )
    if tip_link is None:
        tip_link = path_joints[-1].child if path_joints else base_link

    body_of = {base_link: (-1, np.eye(4))}
    placements, axes, names, kinds, limits = [], [], [], [], []
    for j in order:
        body, pose = body_of[j.parent]
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
        if j in movable:
            axis = _axis(j)
            placements.append(pose @ origin)
            axes.append(axis)
            names.append(j.name)
            kinds.append(MOVABLE[j.type])
            limits.append(_limits(j))
            body_of[j.child] = (len(names) - 1, np.eye(4))
        else:
            motion = np.eye(4)
            if j.name in locked:
                motion = joint_motion(MOVABLE[j.type], _axis(j), float(locked[j.name]))
            body_of[j.child] = (body, pose @ origin @ motion)

    moving = [name for name, (body, _) in body_of.items() if body >= 0]
    link_params = np.stack([_link_parameters(links[n]) for n in moving]) if moving else None
    return Chain(
        base_link=base_link,
        tip_link=tip_link,
        joint_names=tuple(names),
        joint_types=tuple(kinds),
        placements=np.asarray(placements).reshape(-1, 4, 4),
        axes=np.asarray(axes).reshape(-1, 3),
        limits=np.asarray(limits).reshape(-1, 2),
        link_names=tuple(moving),
        link_body=np.asarray([body_of[n][0] for n in moving], int),
        link_maps=np.stack([transform_matrix(body_of[n][1]) for n in moving]),
        link_parameters=link_params,
        frames=body_of,
        gravity=root_to_base[:3, :3].T @ gravity,
    )


def _finite_vector(name: str, value, size: int | None) -> np.ndarray:
    """`value` as finite floats: `size` of them, or one number for ``size=None``."""
    try:
        array = np.asarray(value, float)
    except (TypeError, ValueError):
        array = None
    shape = () if size is None else (size,)
    if array is None or array.shape != shape or not np.all(np.isfinite(array)):
        what = "a finite number" if size is None else f"{size} finite numbers"
        raise ValueError(f"`{name}` must be {what}, got {value!r}.")
    return array


def _root_to_base(base_link, parent_joint, locked) -> np.ndarray:
    pose = np.eye(4)
    link = base_link
    while link in parent_joint:
        j = parent_joint[link]
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
        if j.type == "fixed":
            motion = np.eye(4)
        elif j.name in locked:
            motion = joint_motion(MOVABLE[j.type], _axis(j), float(locked[j.name]))
        else:
            raise ValueError(
                f"Joint {j.name!r} ({j.type}) lies between the URDF root and `base_link` "
                f"{base_link!r}: the base must be fixed. Lock it or choose another base_link."
            )
        pose = origin @ motion @ pose
        link = j.parent
    return pose


def _serial_path(movable, tip_link, base_link, links, parent_joint, order):
    """The movable joints base to tip; raises if there are none, or if any movable joint
    is off that path."""
    if tip_link is not None:
        if tip_link not in links:
            raise _unknown("`tip_link`", tip_link, links)
        path, link = [], tip_link
        while link != base_link:
            if link not in parent_joint:
                raise ValueError(
                    f"`tip_link` {tip_link!r} is not below `base_link` {base_link!r}."
                )
            path.append(parent_joint[link])
            link = parent_joint[link].parent
        on_path = [j for j in reversed(path) if j in movable]
    else:
        # The deepest movable joint must have every other one among its ancestors.
        paths = [_movable_above(j.child, base_link, parent_joint, movable) for j in movable]
        on_path = next((p for p in paths if len(p) == len(movable)), [])
        if movable and not on_path:
            raise _choose_tip(base_link, order, parent_joint, movable)
    if not on_path:
        tip = base_link if tip_link is None else tip_link
        raise ValueError(
            f"The chain has no movable joint between `base_link` {base_link!r} and "
            f"`tip_link` {tip!r}: a robot needs at least one revolute, continuous or prismatic "
            "joint there that is not fixed or locked."
        )
    off = [j.name for j in movable if j not in on_path]
    if off:
        lock = ", ".join(f"{n!r}: 0.0" for n in off)
        raise ValueError(
            f"Not a serial chain: joint(s) {off} branch off the path from {base_link!r} to "
            f"{tip_link or 'the tip'}. Lock them, e.g. locked_joints={{{lock}}}, or choose "
            "`tip_link`."
        )
    return on_path


def _movable_above(link, base_link, parent_joint, movable) -> list:
    """The movable joints from `base_link` down to `link`, in that order."""
    above = []
    while link != base_link:
        above.append(parent_joint[link])
        link = parent_joint[link].parent
    return [j for j in reversed(above) if j in movable]


def _choose_tip(base_link, order, parent_joint, movable) -> ValueError:
    """The error for a tree without `tip_link`: its leaves, and what to lock for one."""
    parents = {j.parent for j in order}
    leaves = [j.child for j in order if j.child not in parents]
    paths = {leaf: _movable_above(leaf, base_link, parent_joint, movable) for leaf in leaves}
    candidates = sorted(leaf for leaf in leaves if paths[leaf])
    deepest = max(candidates, key=lambda leaf: len(paths[leaf]))  # the first of the longest
    lock = ", ".join(f"{j.name!r}: 0.0" for j in movable if j not in paths[deepest])
    branching = sorted(
        j.name for j in movable if not all(j in paths[leaf] for leaf in candidates)
    )
    return ValueError(
        f"Not a serial chain: the movable joints {branching} lie on separate branches below "
        f"`base_link` {base_link!r}: choose `tip_link` first, one of the leaf links "
        f"{candidates} or a link above one; then lock the movable joints off its path (for "
        f"tip_link={deepest!r}: locked_joints={{{lock}}})."
    )


def _axis(joint) -> np.ndarray:
    axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, float)
    norm = np.linalg.norm(axis)
    if not norm > 0:
        raise ValueError(f"Joint {joint.name!r} has a zero axis.")
    return axis / norm


def _limits(joint) -> tuple[float, float]:
    if joint.type == "continuous" or joint.limit is None:
        return (-np.inf, np.inf)
    lower, upper = joint.limit.lower, joint.limit.upper
    return (
        -np.inf if lower is None else float(lower),
        np.inf if upper is None else float(upper),
    )


def _link_parameters(link) -> np.ndarray:
    """The link's 10 parameters about its own frame, from ``<inertial>`` (zero if none)."""
    inertial = link.inertial
    if inertial is None or inertial.mass is None:
        return np.zeros(10)
    origin = np.eye(4) if inertial.origin is None else np.asarray(inertial.origin, float)
    inertia = np.zeros((3, 3)) if inertial.inertia is None else inertial.inertia
    problem = rigid_body_problem(inertia)
    if problem:
        raise URDFError(f"The inertia of link {link.name!r} {problem}, got {inertia.tolist()}.")
    return from_com(float(inertial.mass), origin[:3, 3], inertia, origin[:3, :3])
