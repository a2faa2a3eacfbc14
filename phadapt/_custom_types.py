"""jaxtyping aliases shared across phadapt (after ``diffrax/_custom_types.py``)."""

from collections.abc import Callable
from typing import Any, TypeAlias

from jaxtyping import Array, ArrayLike, Bool, Float, Int

#: Generalized coordinates q, momenta p, velocities q' (one entry per joint).
Vector: TypeAlias = Float[Array, " k"]
#: A k x k matrix such as M(q), D(q, q'), Kp, Kd.
Matrix: TypeAlias = Float[Array, "k k"]
#: The uncertain parameters z (or their estimates zhat), one entry per parameter.
ParamVector: TypeAlias = Float[Array, " m"]
#: The regressor Delta of eq. (31): one column per uncertain parameter.
Regressor: TypeAlias = Float[Array, "k m"]
#: A scalar array.
Scalar: TypeAlias = Float[Array, ""]
ScalarLike: TypeAlias = Float[ArrayLike, ""]
#: Parameters handed to the user's model functions: name -> scalar.
Params: TypeAlias = dict[str, Any]

MassMatrixFn: TypeAlias = Callable[[Vector, Params], Matrix]
#: ``(q, v, params) -> M(q) v``.
MassActionFn: TypeAlias = Callable[[Vector, Vector, Params], Vector]
PotentialFn: TypeAlias = Callable[[Vector, Params], Scalar]
#: ``(q, x, y, params) -> d/dq (x^T M(q) y)``.
MassFormGradientFn: TypeAlias = Callable[[Vector, Vector, Vector, Params], Vector]
#: ``(q, products, rates, gravity, params) -> Params``: the gradient in ``params`` of
#: ``sum x^T M y + sum x^T M'[u] y + gravity^T rho`` (`MechanicalSystem`).
InertiaCovectorFn: TypeAlias = Callable[..., Params]
InertialTorqueFn: TypeAlias = Callable[[Vector, Vector, Vector, Vector, Params], Vector]
DampingFn: TypeAlias = Callable[[Vector, Vector, Params], Matrix]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "Float",
    "Int",
    "Vector",
    "Matrix",
    "ParamVector",
    "Regressor",
    "Scalar",
    "ScalarLike",
    "Params",
    "MassMatrixFn",
    "MassActionFn",
    "PotentialFn",
    "InertiaCovectorFn",
    "InertialTorqueFn",
    "MassFormGradientFn",
    "DampingFn",
]
