"""Systems layer: the port-Hamiltonian plant (12)-(13), its model terms, the A.4 check and
the built-in models. Imports nothing else of phadapt's."""

from ._affine import check_affine as check_affine
from ._fast_paths import RobotDynamics as RobotDynamics
from ._linalg import (
    matvec as matvec,
    positive_definite as positive_definite,
    quadratic as quadratic,
    smallest_eigenvalue as smallest_eigenvalue,
    solve_spd as solve_spd,
)
from ._mechanics import (
    coriolis as coriolis,
    inertia_covector_autodiff as inertia_covector_autodiff,
    inverse_dynamics as inverse_dynamics,
    parameter_covector as parameter_covector,
)
from ._models import (
    GRAVITY as GRAVITY,
    PAPER_CONSTANTS as PAPER_CONSTANTS,
    PAPER_PARAMETERS as PAPER_PARAMETERS,
    pendulum as pendulum,
    planar_2r as planar_2r,
    planar_2r_damping as planar_2r_damping,
    planar_2r_mass_matrix as planar_2r_mass_matrix,
    planar_chain_autodiff as planar_chain_autodiff,
    vertical_2r as vertical_2r,
)
from ._system import MechanicalSystem as MechanicalSystem
