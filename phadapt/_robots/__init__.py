"""Robots from URDF: serial chains with inertial parameters in robot units.

Private subpackage; the names below are its interface.
"""

from ._build import RobotModel as RobotModel, from_urdf as from_urdf, load_robot as load_robot
from ._catalog import (
    ROBOTS as ROBOTS,
    RobotSpec as RobotSpec,
    robot as robot,
    robot_path as robot_path,
    robot_spec as robot_spec,
)
from ._chains import planar_chain as planar_chain
from ._identifiability import (
    Identifiability as Identifiability,
    identifiability as identifiability,
    identifiable_parameters as identifiable_parameters,
    inverse_dynamics as inverse_dynamics,
    torque_regressor as torque_regressor,
)
from ._parameters import (
    INERTIAL_NAMES as INERTIAL_NAMES,
    Friction as Friction,
    Payload as Payload,
    from_com as from_com,
    parameter_names as parameter_names,
    pose_from_xyz_rpy as pose_from_xyz_rpy,
    transform as transform,
)
from ._urdf import Chain as Chain, parse_chain as parse_chain
