"""A catalog of real arms from ``example-robot-data``: Franka Panda, UR5, Kinova Jaco.

Each `RobotSpec` states what a user would otherwise look up: the URDF, the flange (tool)
frame, the gripper joints locked and where, the published joint torque limits, a home
configuration, a smooth joint-space reference around it, gains, and a default payload.
`robot(name)` builds the `RobotModel` with the payload's 10 parameters uncertain
(nominal: no payload; real: the stated one). The controller objects themselves are made
one layer up (``phadapt._cases``); here everything is plain numbers.

Torque limits:

- Panda: 87, 87, 87, 87, 12, 12, 12 N m (Franka's published limits; they equal the
  URDF's ``<limit effort>``).
- UR5: 150, 150, 150, 28, 28, 28 N m (Universal Robots' sizes 3-3-3-1-1-1; equal to the
  URDF's ``effort``).
- Kinova Jaco 2 (``j2s6s200``): 40, 80, 40, 20, 20, 20 N m, read from the URDF's
  ``<limit effort=...>`` (Kinova publishes peak torques per actuator size; the URDF's
  values are what the description ships and what we use).
"""

import dataclasses
import importlib.metadata
import importlib.resources
import tomllib

import numpy as np

from .._checks import is_integer
from ._build import RobotModel, load_robot
from ._parameters import Payload

INSTALL_HINT = 'pip install "phadapt[robots]"'


def robot_path(relative: str) -> str:
    """The absolute path of a file shipped by the ``example-robot-data`` wheel, which
    the catalog's URDFs come from.

    **Arguments:**

    - `relative`: the path inside its ``share/example-robot-data/robots/`` folder, e.g.
      ``"panda_description/urdf/panda.urdf"`` (a `RobotSpec`'s `urdf`).

    **Returns:** the absolute path (a `str`) of the installed file.

    **Raises:** `ModuleNotFoundError` naming ``pip install "phadapt[robots]"`` when
    example-robot-data is not installed; `FileNotFoundError` for a file it does not ship.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise ModuleNotFoundError(
            f"The robot catalog needs example-robot-data (and yourdfpy): {INSTALL_HINT}."
        ) from None
    for f in dist.files or ():
        if str(f).endswith("example-robot-data/robots/" + relative):
            return str(dist.locate_file(f))
    raise FileNotFoundError(f"example-robot-data ships no {relative!r}.")


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """One arm of the catalog (`ROBOTS`): everything a user would otherwise look up to
    control it. Angles in rad, torques in N m, per-joint tuples in chain order (base to
    flange).

    **Fields:**

    - `name`: its catalog key (``"panda"``, ``"ur5"``, ``"kinova"``); `title`: one line
      describing it (as ``phadapt systems`` prints it).
    - `urdf`: path inside example-robot-data's ``robots/`` folder (see `robot_path`).
    - `joints`: its arm joints, base to flange.
    - `tip_link`: the flange (tool) frame; the payload is fixed there.
    - `locked_joints`: ``{joint: position}`` held fixed (the gripper, held open at this
      width, in m).
    - `torque_limits`: the published joint torque limits (N m): Panda 87, 87, 87, 87, 12,
      12, 12; UR5 150, 150, 150, 28, 28, 28; Kinova Jaco 2 40, 80, 40, 20, 20, 20 (the
      URDF's ``<limit effort>``).
    - `home`: the reference's centre (rad).
    - `amplitude` (rad), `frequency` (rad/s): the reference
      ``q_d(t) = home + amplitude sin(frequency t)`` per joint (distinct frequencies
      excite the payload parameters).
    - `kp`, `kd`: diagonal gains (N m/rad, N m s/rad).
    - `payload`: the default `Payload` (mass in kg, centre-of-mass offset from the flange
      in m).

    `dof` is the number of moving joints; `first_joints(k)` the same arm with only its
    first `k` joints moving.
    """

    name: str
    title: str
    urdf: str
    joints: tuple
    tip_link: str
    locked_joints: dict
    torque_limits: tuple
    home: tuple
    amplitude: tuple
    frequency: tuple
    kp: tuple
    kd: tuple
    payload: Payload

    @property
    def dof(self) -> int:
        return len(self.home)

    def first_joints(self, k: int) -> "RobotSpec":
        """The same arm with only its first `k` joints moving: the others are locked at
        `home` (their links ride on joint k's body), every per-joint field truncated.
        For small studies and for measuring how cost grows with the number of joints.

        **Arguments:**

        - `k`: the number of joints kept moving, ``1 <= k <= dof``.

        **Returns:** a `RobotSpec` (this one when ``k == dof``).

        **Raises:** `ValueError` if `k` is not an integer or is out of range.
        """
        if not is_integer(k):
            raise ValueError(f"`k` (the joints kept moving) must be an integer, got {k!r}.")
        if not 1 <= k <= self.dof:
            raise ValueError(f"{self.name} has {self.dof} joints; cannot keep {k}.")
        if k == self.dof:
            return self
        locked = dict(self.locked_joints)
        locked |= {self.joints[j]: float(self.home[j]) for j in range(k, self.dof)}
        cut = {f: getattr(self, f)[:k] for f in _PER_JOINT}
        title = f"{self.title}; joints {k + 1}-{self.dof} locked at home"
        return dataclasses.replace(self, locked_joints=locked, title=title, **cut)


_PER_JOINT = ("joints", "torque_limits", "home", "amplitude", "frequency", "kp", "kd")


def _catalog() -> dict:
    """The `RobotSpec` of each arm of ``catalog.toml`` (the catalog is data, kept apart)."""
    text = importlib.resources.files(__package__).joinpath("catalog.toml").read_text()
    specs = {}
    for name, entry in tomllib.loads(text).items():
        payload = entry.pop("payload")
        tuples = {k: tuple(v) for k, v in entry.items() if isinstance(v, list)}
        specs[name] = RobotSpec(
            name=name,
            **(entry | tuples),
            payload=Payload(payload["link"], mass=payload["mass"], com=tuple(payload["com"])),
        )
    return specs


ROBOTS = _catalog()
"""``{name: RobotSpec}`` of the catalog: ``"panda"`` (Franka Emika Panda, 7 DoF),
``"ur5"`` (Universal Robots UR5, 6 DoF) and ``"kinova"`` (Kinova Jaco 2 ``j2s6s200``,
6 DoF), from ``example-robot-data``; see `RobotSpec`, `robot` and `phadapt.case`.
"""


def robot_spec(name: str, joints: int | None = None) -> RobotSpec:
    """The catalog entry called `name`, optionally cut to its first joints.

    **Arguments:**

    - `name`: a key of `ROBOTS`: ``"panda"``, ``"ur5"``, ``"kinova"``.
    - `joints`: keep only the first `joints` moving (`RobotSpec.first_joints`); default
      ``None``, all of them.

    **Returns:** the `RobotSpec`.

    **Raises:** `ValueError` for a name not in the catalog, or `joints` outside
    ``1..dof``.
    """
    if name not in ROBOTS:
        raise ValueError(f"Unknown robot {name!r}; the catalog has {sorted(ROBOTS)}.")
    spec = ROBOTS[name]
    return spec if joints is None else spec.first_joints(joints)


def robot(
    name: str,
    *,
    payload: Payload | None = None,
    uncertain=None,
    friction=None,
    joints: int | None = None,
) -> RobotModel:
    """The catalog arm `name` as a `RobotModel` (`load_robot` on its URDF), its gripper
    locked and the payload fixed at the flange.

    **Arguments:**

    - `name`: a key of `ROBOTS`: ``"panda"``, ``"ur5"``, ``"kinova"``.
    - `payload`: a `Payload` at the flange; default the spec's (`RobotSpec.payload`).
    - `uncertain`: as `load_robot`'s; default ``{payload.name: (zeros(10), None)}``: the
      payload's 10 parameters unknown, nominal 0 (no payload), real the stated payload.
    - `friction`: as `load_robot`'s (a `Friction`, or its `viscous` argument alone);
      default ``None``: zero viscous friction (the ``d1..dk`` parameters at 0).
    - `joints`: keep only the first `joints` moving, the rest locked at home
      (`RobotSpec.first_joints`); default ``None``, all of them.

    **Returns:** a `RobotModel`: the `system`, the static `chain`, the payload, forward
    kinematics and the build time.

    **Raises:** `ValueError` for a name not in the catalog, `joints` out of range, or
    unknown parameter names in `uncertain` (see `load_robot`); `ModuleNotFoundError`
    naming ``pip install "phadapt[robots]"`` when the extra is missing.
    """
    spec = robot_spec(name, joints)
    payload = spec.payload if payload is None else payload
    if uncertain is None:
        uncertain = {payload.name: (np.zeros(10), None)}
    return load_robot(
        robot_path(spec.urdf),
        tip_link=spec.tip_link,
        locked_joints=spec.locked_joints,
        payload=payload,
        uncertain=uncertain,
        friction=friction,
    )
