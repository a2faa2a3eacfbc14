"""Analysis layer: persistent excitation of the regressor (31) along a motion. Imports
the systems, controllers and simulation layers."""

from ._excitation import (
    Excitation as Excitation,
    desired_excitation as desired_excitation,
    excitation as excitation,
    solution_excitation as solution_excitation,
)
