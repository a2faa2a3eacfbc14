"""Robot arms from their URDF: serial chains of revolute and prismatic joints whose link
inertias, payload and joint friction are uncertain parameters in robot units, and which
parameter combinations a motion can identify.

    import phadapt
    urdf = phadapt.robots.robot_path("panda_description/urdf/panda.urdf")  # or your file
    arm = phadapt.robots.load_robot(urdf, tip_link="panda_link8",
                                    locked_joints={"panda_finger_joint1": 0.0,
                                                   "panda_finger_joint2": 0.0},
                                    payload=phadapt.robots.Payload("panda_link8", mass=1.0))
    system = arm.system   # a MechanicalSystem: simulate, Monte Carlo, tune as any other

    panda = phadapt.robots.robot("panda")   # the catalog: panda, ur5, kinova
    case = phadapt.case("panda")            # system + reference + gains + torque limits

Parsing needs the ``[robots]`` extra (``pip install "phadapt[robots]"``).
"""

from .._batch import PayloadSampler as PayloadSampler
from .._robots import (
    INERTIAL_NAMES as INERTIAL_NAMES,
    ROBOTS as ROBOTS,
    Chain as Chain,
    Friction as Friction,
    Identifiability as Identifiability,
    Payload as Payload,
    RobotModel as RobotModel,
    RobotSpec as RobotSpec,
    from_com as from_com,
    from_urdf as from_urdf,
    identifiability as identifiability,
    identifiable_parameters as identifiable_parameters,
    inverse_dynamics as inverse_dynamics,
    load_robot as load_robot,
    parameter_names as parameter_names,
    parse_chain as parse_chain,
    pose_from_xyz_rpy as pose_from_xyz_rpy,
    robot as robot,
    robot_path as robot_path,
    robot_spec as robot_spec,
    torque_regressor as torque_regressor,
    transform as transform,
)

__all__ = [
    "INERTIAL_NAMES",
    "Chain",
    "Friction",
    "Identifiability",
    "Payload",
    "PayloadSampler",
    "ROBOTS",
    "RobotModel",
    "RobotSpec",
    "from_com",
    "from_urdf",
    "identifiability",
    "identifiable_parameters",
    "inverse_dynamics",
    "load_robot",
    "parameter_names",
    "parse_chain",
    "pose_from_xyz_rpy",
    "robot",
    "robot_path",
    "robot_spec",
    "torque_regressor",
    "transform",
]
