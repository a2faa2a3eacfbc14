"""``case(name)``: the system, desired trajectory and gains the command line runs.

Names: the paper's ``planar_2r`` (the default everywhere), ``vertical_2r``, ``pendulum``,
``chain:K`` (`planar_chain`), the catalog arms ``panda``, ``ur5``, ``kinova``
(`phadapt._robots._catalog`), or any URDF serial chain (``urdf=PATH``).

For robots, ``uncertain`` is ``{NAME: None | (nominal, real)}`` (what the command line
reads from ``--uncertain``); a NAME is a parameter (``payload.m``, ``panda_link7.izz``,
``d3``) or a whole body (``payload``, ``panda_link7``: its 10 inertial parameters). A bare
(``None``) payload name is unknown with nominal 0 (no payload) and the stated payload as
real value; any other bare name keeps its model value for both (a Monte Carlo spread then
varies the real one).
"""

import dataclasses
from collections.abc import Mapping

import numpy as np

from .._controllers import Gains, Sinusoid, paper_gains, paper_trajectory
from .._robots import (
    ROBOTS,
    Payload,
    RobotModel,
    load_robot,
    parameter_names,
    planar_chain,
    robot_spec,
)
from .._robots._catalog import robot_path
from .._robots._urdf import load_urdf, parse_chain
from .._systems import MechanicalSystem, pendulum, planar_2r, vertical_2r

#: ``name: description`` of every built-in name (`case`); ``chain:K`` stands for any K.
SYSTEMS = {
    "planar_2r": "the paper's 2R arm in the horizontal plane, Table I (default)",
    "vertical_2r": "the 2R arm in a vertical plane (gravity)",
    "pendulum": "a 1-DoF pendulum with viscous friction",
    "chain:K": "a K-link planar chain (e.g. chain:4), masses and dampers uncertain",
} | {name: spec.title + ", payload unknown" for name, spec in ROBOTS.items()}
"""``{name: description}`` of every name `case` (and ``--system``) accepts, as
``phadapt systems`` lists them: ``planar_2r`` (the default), ``vertical_2r``,
``pendulum``, ``chain:K`` (any positive K), the catalog arms ``panda``, ``ur5``,
``kinova`` (`phadapt.robots.ROBOTS`) and ``panda:K``.
"""
SYSTEMS["panda:K"] = "the Panda with only joints 1..K moving, the rest locked at home"

# Adaptation gains by kind of parameter (mass, first moment, inertia, friction).
_KA_BY_SUFFIX = {"m": 2.0, "mcx": 0.2, "mcy": 0.2, "mcz": 0.2}
_KA_INERTIA, _KA_FRICTION = 0.02, 1.0


@dataclasses.dataclass(frozen=True)
class Case:
    """A named system with its default desired motion and gains, as `case` returns it:
    ready for ``AdaptivePH(case.system, case.trajectory, case.gains)`` and friends.

    **Fields:**

    - `name`: the name it was built from (``"planar_2r"``, ``"chain:4"``, ``"panda:2"``,
      ``"urdf:<path>"``, ...).
    - `description`: one line, as in `SYSTEMS`.
    - `system`: the `MechanicalSystem`.
    - `trajectory`: the desired motion: the paper's reference (42)-(43) for the 2-DoF
      models, otherwise a `Sinusoid` (for robots, around the home configuration).
    - `gains`: the `Gains` (diagonal; for robots, the adaptation gain by kind of
      parameter: mass, first moment, inertia, friction).
    - `torque_limits`: per joint (N m) for the catalog arms; ``None`` for the built-in
      models and `urdf` chains (default ``None``).
    - `robot`: the `phadapt.robots.RobotModel` (chain, frames, forward kinematics) for
      robots, else ``None`` (default).
    - `build_seconds`: wall clock of building a robot's system (s; default 0.0).
    """

    name: str
    description: str
    system: MechanicalSystem
    trajectory: object
    gains: Gains
    torque_limits: np.ndarray | None = None
    robot: RobotModel | None = None
    build_seconds: float = 0.0


def _ka(name: str) -> float:
    if "." not in name:
        return _KA_FRICTION
    suffix = name.rsplit(".", 1)[1]
    return _KA_BY_SUFFIX.get(suffix, _KA_INERTIA)


def _robot_uncertain(uncertain: dict | None, payload: Payload | None) -> dict:
    """`load_robot`'s ``uncertain`` from `case`'s."""
    if uncertain is None:
        uncertain = {} if payload is None else {payload.name: None}
    pairs = {}
    payload_names = () if payload is None else parameter_names(payload.name)
    for name, pair in uncertain.items():
        if pair is not None:
            pairs[name] = pair
        elif payload is not None and name == payload.name:
            pairs[name] = (np.zeros(10), None)
        elif name in payload_names:
            pairs[name] = (0.0, None)
        else:
            pairs[name] = (None, None)
    return pairs


def _robot_case(name, description, model, torque_limits, home, amplitude, frequency, kp, kd):
    system = model.system
    ka = [_ka(n) for n in system.parameter_names]
    if not ka:
        raise ValueError(
            f"{name}: nothing is uncertain; give a payload or --uncertain (e.g. payload,d1)."
        )
    trajectory = Sinusoid(amplitude=amplitude, frequency=frequency, offset=home)
    return Case(
        name=name,
        description=description,
        system=system,
        trajectory=trajectory,
        gains=Gains.diagonal(kp, kd, ka),
        torque_limits=None if torque_limits is None else np.asarray(torque_limits, float),
        robot=model,
        build_seconds=model.build_seconds,
    )


def case(
    name: str = "planar_2r",
    *,
    urdf=None,
    payload_mass: float | None = None,
    uncertain: Mapping[str, tuple[float, float] | None] | None = None,
    joints: int | None = None,
) -> Case:
    """The system called `name` (a key of `SYSTEMS`), or the URDF chain at `urdf`, with
    its default desired motion and gains: what ``--system`` / ``--urdf`` run.

    **Arguments:**

    - `name`: ``"planar_2r"`` (default), ``"vertical_2r"``, ``"pendulum"``,
      ``"chain:K"``, a catalog arm ``"panda"``, ``"ur5"``, ``"kinova"``, or
      ``"panda:K"`` (any catalog arm, only its first K joints moving). Ignored when
      `urdf` is given.
    - `urdf`: the path of any URDF serial chain, used instead of `name` (the case is
      named ``"urdf:<path>"``); its payload is a point mass 5 cm along the tip frame's z.
    - `payload_mass`: robots only: the payload's mass (kg), replacing the default (the
      catalog spec's payload; 1 kg for `urdf`).
    - `uncertain`: robots only: the unknown parameters, ``{name: None | (nominal,
      real)}`` (e.g. ``{"payload.m": None, "d1": (0.0, 0.5)}``). A name is a parameter
      (``payload.m``, ``panda_link7.izz``, ``d3``) or a whole body (its 10 inertial
      parameters); a bare payload name is unknown with nominal 0 (no payload) and the
      stated payload as real value, any other bare name keeps its model value for both.
      Default: the payload's 10 parameters.
    - `joints`: catalog arms only: keep only the first `joints` moving, the rest locked
      at home (``"panda"`` with ``joints=2``: a 2-DoF Panda shoulder carrying the rest of
      the arm and the payload); default all.

    **Returns:** a `Case`: system, trajectory, gains, and for robots the torque limits
    and the `phadapt.robots.RobotModel`.

    **Raises:** `ValueError` for an unknown name (or one that is not a string), a
    malformed ``chain:K`` or ``panda:K``, an `uncertain` that is not a mapping, robot arguments given to a
    built-in model, or a robot with nothing uncertain; `ModuleNotFoundError` naming
    ``pip install "phadapt[robots]"`` when a robot needs the missing extra.
    """
    if uncertain is not None and not isinstance(uncertain, Mapping):
        raise ValueError(
            "`uncertain` must be a mapping {name: None | (nominal, real)}, e.g. "
            f"{{'payload.m': None, 'd1': (0.0, 0.5)}}; got {type(uncertain).__name__}."
        )
    if urdf is not None:
        return _urdf_case(urdf, payload_mass, uncertain)
    if not isinstance(name, str):
        raise ValueError(
            f"`name` must be a string, one of {sorted(SYSTEMS)}, got {type(name).__name__}."
        )
    robot_name, _, count = name.partition(":")
    if robot_name in ROBOTS and count:
        if not count.isdigit():
            raise ValueError(f"{name!r}: write {robot_name}:K with K the joints to keep.")
        name, joints = robot_name, int(count)
    if name in ROBOTS:
        spec = robot_spec(name, joints)
        payload = spec.payload
        if payload_mass is not None:
            payload = dataclasses.replace(payload, mass=float(payload_mass))
        model = load_robot(
            robot_path(spec.urdf),
            tip_link=spec.tip_link,
            locked_joints=spec.locked_joints,
            payload=payload,
            uncertain=_robot_uncertain(uncertain, payload),
        )
        return _robot_case(
            name if joints is None else f"{name}:{spec.dof}",
            spec.title + ", payload unknown",
            model,
            spec.torque_limits,
            spec.home,
            spec.amplitude,
            spec.frequency,
            spec.kp,
            spec.kd,
        )
    if payload_mass is not None or uncertain or joints is not None:
        raise ValueError(
            f"--payload, --uncertain and joints apply to robots (panda, ur5, kinova, --urdf), "
            f"not to {name!r}."
        )
    if name in ("planar_2r", "vertical_2r", "pendulum"):
        system = {"planar_2r": planar_2r, "vertical_2r": vertical_2r, "pendulum": pendulum}[
            name
        ]()
        k = system.dof
        if k == 2:
            trajectory, gains = paper_trajectory(), paper_gains()
        else:
            trajectory = Sinusoid(amplitude=(0.5,), frequency=(1.0,))
            gains = Gains.diagonal((20.0,), (10.0,), (3.0, 10.0))
        return Case(name, SYSTEMS[name], system, trajectory, gains)
    if name.startswith("chain:"):
        try:
            k = int(name.split(":", 1)[1])
        except ValueError:
            k = 0
        if k < 1:
            raise ValueError(f"{name!r}: write chain:K with a positive integer K.")
        system = planar_chain(k)
        trajectory = Sinusoid(amplitude=[1.0 / (1 + j) for j in range(k)], frequency=[1.0] * k)
        scale = min(1.0, (2.0 / k) ** 3)  # as benchmarks/_cases.py chain_case: calm estimates
        gains = Gains.diagonal([20.0] * k, [10.0] * k, [3.0 * scale] * k + [10.0 * scale] * k)
        return Case(name, SYSTEMS["chain:K"], system, trajectory, gains)
    raise ValueError(
        f"Unknown system {name!r}; choose from {sorted(SYSTEMS)} or give --urdf PATH "
        "(list them with `phadapt systems`)."
    )


def _urdf_case(path, payload_mass, uncertain) -> Case:
    chain = parse_chain(load_urdf(path))
    payload = Payload(chain.tip_link, mass=1.0 if payload_mass is None else payload_mass)
    payload = dataclasses.replace(payload, com=(0.0, 0.0, 0.05))
    model = load_robot(path, payload=payload, uncertain=_robot_uncertain(uncertain, payload))
    limits = chain.limits
    finite = np.all(np.isfinite(limits), axis=1)
    home = np.where(finite, limits.mean(axis=1), 0.0)
    span = np.where(finite, limits[:, 1] - limits[:, 0], 2 * np.pi)
    k = chain.dof
    amplitude = np.minimum(0.3, 0.25 * span)
    frequency = 0.6 + 0.1 * np.arange(k)
    return _robot_case(
        f"urdf:{path}",
        f"{k}-joint chain of {path}, {payload.mass} kg payload at {chain.tip_link}",
        model,
        None,
        home,
        amplitude,
        frequency,
        [100.0] * k,
        [20.0] * k,
    )
