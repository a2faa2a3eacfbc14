"""`from_urdf`: a `MechanicalSystem` from a URDF serial chain, parameters in robot units.

Parameter names (all of them live in ``params``; the ones in `uncertain` are the ``z`` of
A.4, eq. (25), the rest are constants at their URDF values):

- ``"<link>.m", "<link>.mcx", ..., "<link>.izz"``: the 10 inertial parameters of every URDF
  link on a moving body, about the LINK frame (`_parameters`, Pinocchio's
  ``toDynamicParameters`` order). Links merged by fixed or locked joints keep their own
  names; the body sums them through constant linear maps.
- ``"<payload>.m", ...``: the same 10 for each `Payload`, about the payload frame.
- ``"d1".."dk"``: viscous friction of joint j (chain order, 1-based), always present
  (default 0); ``"fc1".."fck"``: Coulomb friction, only when `Friction.coulomb` is given.
"""

import dataclasses
import difflib
import functools
import time
import warnings
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._compile import jit
from .._systems import MechanicalSystem, RobotDynamics
from ._kinematics import (
    _add,
    frame_pose,
    inertia_covector,
    inertial_torque,
    mass_action,
    mass_form_gradient,
    mass_matrix,
    potential,
)
from ._parameters import Friction, Payload, body_problem, parameter_names, transform_matrix
from ._urdf import Chain, load_urdf, parse_chain
from ._validation import MAX_MAGNITUDE


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """What `load_robot` builds: the `system` and the static `chain` beside it.

    **Fields:**

    - `system`: the `MechanicalSystem`.
    - `chain`: the static kinematic `Chain`.
    - `payloads`: the `Payload`s attached.
    - `body_parameters(params) -> (k, 10)`: each body's parameters in its body frame
      (links merged and payloads added), comparable with Pinocchio's
      ``model.inertias[j].toDynamicParameters()`` for the same reduced model.
    - `build_seconds`: parsing plus building, wall clock.

    Its method `frame_pose(q, frame) -> (4, 4)` is the forward kinematics of any link frame.
    """

    system: MechanicalSystem
    chain: Chain
    payloads: tuple[Payload, ...]
    body_parameters: object
    build_seconds: float

    def frame_pose(self, q, frame: str):
        return frame_pose(self.chain, q, frame)


def from_urdf(path, **options) -> MechanicalSystem:
    """A `MechanicalSystem` (eq. (12)-(13)) for the serial chain of the URDF at `path`.

    ``M(q)`` by the composite-rigid-body algorithm, ``V(q)`` the gravity potential of all
    moving links (``rho = dV/dq`` by autodiff), ``D(q, q')`` the joint friction of
    `Friction`; all linear in the inertial and friction parameters, so A.4 holds by
    construction.

    **Arguments:**

    - `path`: the URDF file.
    - `**options`: the keyword arguments of `load_robot` (`base_link`, `tip_link`,
      `locked_joints`, `uncertain`, `payload`, `friction`, `gravity`).

    **Returns:** the `MechanicalSystem` alone (`load_robot` also returns the chain).

    **Raises:** `ValueError` as `load_robot`.
    """
    return load_robot(path, **options).system


def load_robot(
    path,
    *,
    base_link: str | None = None,
    tip_link: str | None = None,
    locked_joints: Mapping[str, float] | None = None,
    uncertain: Mapping[str, tuple] | None = None,
    payload: Payload | Sequence[Payload] | None = None,
    friction: Friction | float | Sequence[float] | Mapping[str, float] | None = None,
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    recursive: bool = True,
) -> RobotModel:
    """Parse a URDF and build the robot's `MechanicalSystem` and `Chain`.

    **Main arguments:**

    - `path`: the URDF file (meshes are not loaded).
    - `base_link`: the fixed base (default: the URDF root); the joints above it must be
      fixed. `tip_link`: the end of the chain, e.g. the Panda flange ``"panda_link8"``
      (default: the child of the last movable joint); it names the tool frame only, all
      links fixed below the chain's last joint still count.
    - `locked_joints`: ``{joint: position}`` held fixed (rad or m), e.g. the Panda fingers
      ``{"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}``.

    **Other arguments:**

    - `uncertain`: ``{name: (nominal, real)}`` over the parameter names (``"<link>.m"``,
      ``"<link>.mcx"``, ..., ``"d1"``, ...); ``None`` for either value means the URDF (or
      payload) value. A link or payload name as key (``"panda_link7"``) makes all its 10
      parameters uncertain, with 10-vectors (or ``None``) as values.
    - `payload`: one `Payload` or several (distinct names).
    - `friction`: a `Friction`, or its `viscous` argument alone.
    - `gravity`: in the URDF root frame (m/s^2).
    - `recursive`: give the system the chain's ``O(k)`` recursions as its `fast_paths`
      (a `RobotDynamics`: the mass action ``M(q) v``, Featherstone Sec. 5.3, which the
      plant and the laws differentiate instead of ``M``, the kinetic-energy gradients, the
      parameter covector the adaptive laws take ``Delta^T ybar`` from and the model terms
      of (30)) (default); ``False`` leaves them out, so every product goes through ``M(q)`` and
      autodiff (the generic path, the same numbers to rounding: for checks).

    **Returns:** a `RobotModel`: the `system`, the static `chain`, the payloads, forward
    kinematics and the build time.

    **Raises:** `ValueError` for unknown link, joint or parameter names, non-serial chains
    and unsupported joints, locked positions or a `gravity` that are not finite numbers
    (see `parse_chain`), a `payload` that is not a `Payload`, more than `MAX_DOF` moving
    joints (it warns past `SLOW_DOF`: the build compiles for minutes), a parameter value
    beyond 1e12 in magnitude, or a robot whose mass matrix fails the system's checks (the
    message names the file).
    """
    start = time.perf_counter()
    chain = parse_chain(
        load_urdf(path),
        base_link=base_link,
        tip_link=tip_link,
        locked_joints=locked_joints,
        gravity=gravity,
    )
    _check_dof(path, chain.dof)
    payloads = _as_payloads(payload)
    friction = friction if isinstance(friction, Friction) else Friction(viscous=friction or 0.0)
    defaults = _default_values(chain, payloads, friction)
    for name, value in defaults.items():  # the payloads' and friction's values
        _check_magnitude(f"`{name}`", value)
    uncertain_pairs = _resolve_uncertain(uncertain or {}, defaults, chain, payloads)
    _check_physical(path, uncertain_pairs, defaults, chain, payloads)
    constants = {n: v for n, v in defaults.items() if n not in uncertain_pairs}
    body_parameters = _body_parameters_fn(chain, payloads)
    mass, energy, fast_paths = recursive_functions(lambda params: chain, body_parameters)
    damping = jit(_damping_fn(chain.dof, friction), arrays_only=True)
    system = _checked_system(
        path,
        mass_matrix=mass,
        potential=energy,
        damping=damping,
        fast_paths=fast_paths if recursive else None,
        dof=chain.dof,
        uncertain=uncertain_pairs,
        constants=constants,
    )
    return RobotModel(system, chain, payloads, body_parameters, time.perf_counter() - start)


def recursive_functions(chain_of, body_parameters):
    """``(M, V, RobotDynamics)`` of a serial chain as compiled functions of
    ``(q, ..., params)``: ``M`` by the composite-rigid-body algorithm, ``V`` with its
    written-out gradient and the ``O(k)`` recursions of `_kinematics`.

    `chain_of(params)` gives the `Chain` (a URDF's is constant; a built-in chain reads its
    link lengths and gravity from ``params``, which no derivative is taken in) and
    `body_parameters(params)` the ``(k, 10)`` body parameters, linear (or affine) in the
    uncertain ones: the parameter covector is the bodies' gradient pulled back through it."""
    jit_arrays = functools.partial(jit, arrays_only=True)

    @jit_arrays
    def mass(q, params):
        return mass_matrix(chain_of(params), q, body_parameters(params))

    @jit_arrays
    def energy(q, params):
        return potential(chain_of(params), q, body_parameters(params))

    @jit_arrays
    def action(q, v, params):
        return mass_action(chain_of(params), q, v, body_parameters(params))

    @jit_arrays
    def form_gradient(q, x, y, params):
        return mass_form_gradient(chain_of(params), q, x, y, body_parameters(params))

    @jit_arrays
    def covector(q, products, rates, gravity, params):
        # body parameters are linear in params: pull the bodies' gradient back through them
        _, pullback = jax.vjp(body_parameters, params)
        return pullback(inertia_covector(chain_of(params), q, products, rates, gravity))[0]

    @jit_arrays
    def model_torque(q, a, u, w, params):
        return inertial_torque(chain_of(params), q, a, u, w, body_parameters(params))

    fast_paths = RobotDynamics(
        mass_action=action,
        mass_form_gradient=form_gradient,
        inertia_covector=covector,
        inertial_torque=model_torque,
    )
    return mass, energy, fast_paths


#: The most moving joints a robot may have, and the count from which its build is
#: announced: the recursions are unrolled over the chain, so compiling them takes time
#: and memory growing faster than the joints (minutes and gigabytes past a hundred),
#: while the arms phadapt models have a few tens at most.
MAX_DOF = 64
SLOW_DOF = 24


def _check_dof(path, dof: int) -> None:
    if dof > MAX_DOF:
        raise ValueError(
            f"The robot of {path} has {dof} moving joints; at most {MAX_DOF} are "
            "supported (compiling its unrolled dynamics would take many minutes and "
            "gigabytes): lock joints (`locked_joints`) or end the chain earlier "
            "(`tip_link`)."
        )
    if dof > SLOW_DOF:
        warnings.warn(
            f"The robot of {path} has {dof} moving joints: compiling its dynamics takes "
            "minutes at this size.",
            stacklevel=3,
        )


def _checked_system(path, **fields) -> MechanicalSystem:
    """The robot's `MechanicalSystem`; its eager checks' refusal names the URDF (the
    user wrote the file, not the functions phadapt built from it)."""
    try:
        return MechanicalSystem(**fields)
    except ValueError as error:
        raise ValueError(f"The robot of {path} is refused: {error}") from None


def _as_payloads(payload) -> tuple[Payload, ...]:
    if payload is None:
        return ()
    payloads = (payload,) if isinstance(payload, Payload) else tuple(payload)
    for p in payloads:
        if not isinstance(p, Payload):
            raise ValueError(f"`payload` must be a Payload (or several), got {p!r}.")
    names = [p.name for p in payloads]
    if len(set(names)) != len(names):
        raise ValueError(f"Payload names must be distinct, got {names}.")
    return payloads


def _per_joint(value, chain: Chain, label: str) -> np.ndarray:
    k = chain.dof
    if isinstance(value, Mapping):
        out = np.zeros(k)
        for name, v in value.items():
            if name not in chain.joint_names:
                close = difflib.get_close_matches(name, chain.joint_names, n=3)
                raise ValueError(
                    f"`{label}`: {name!r} is not a movable joint of the chain "
                    f"{list(chain.joint_names)}"
                    + (f"; did you mean {close}?" if close else ".")
                )
            out[chain.joint_names.index(name)] = float(v)
        return out
    if np.ndim(value) == 0:
        return np.full(k, float(value))
    out = np.asarray(value, float)
    if out.shape != (k,):
        raise ValueError(f"`{label}` needs {k} values (one per joint), got {out.shape}.")
    return out


def _default_values(chain: Chain, payloads, friction: Friction) -> dict[str, float]:
    values = {}
    for link, pi in zip(chain.link_names, chain.link_parameters, strict=True):
        values |= dict(zip(parameter_names(link), pi.tolist(), strict=True))
    taken = set(chain.frames)
    for p in payloads:
        if p.name in taken:
            raise ValueError(f"Payload name {p.name!r} clashes with a link name; rename it.")
        if p.frame not in chain.frames:
            close = difflib.get_close_matches(p.frame, list(chain.frames), n=3)
            raise ValueError(
                f"Payload frame {p.frame!r} is not a link of the chain"
                + (f"; did you mean {close}?" if close else ".")
            )
        if chain.frames[p.frame][0] < 0:
            raise ValueError(
                f"Payload frame {p.frame!r} is fixed to the base: the payload would not move."
            )
        values |= dict(zip(parameter_names(p.name), p.parameters().tolist(), strict=True))
    viscous = _per_joint(friction.viscous, chain, "friction.viscous")
    values |= {f"d{j + 1}": float(v) for j, v in enumerate(viscous)}
    if friction.coulomb is not None:
        coulomb = _per_joint(friction.coulomb, chain, "friction.coulomb")
        values |= {f"fc{j + 1}": float(v) for j, v in enumerate(coulomb)}
    if any(v < 0 for n, v in values.items() if n[0] in "df" and "." not in n):
        raise ValueError("Friction coefficients must be non-negative (D >= 0).")
    return values


def _resolve_uncertain(uncertain, defaults, chain: Chain, payloads) -> dict[str, tuple]:
    groups = {link: parameter_names(link) for link in chain.link_names}
    groups |= {p.name: parameter_names(p.name) for p in payloads}
    pairs = {}
    for key, pair in uncertain.items():
        if not (isinstance(pair, tuple | list) and len(pair) == 2):
            raise ValueError(
                f"`uncertain[{key!r}]` must be a (nominal, real) pair, got {pair!r}."
            )
        if key in defaults:
            names, nominal, real = (key,), [pair[0]], [pair[1]]
        elif key in groups:
            names = groups[key]
            nominal, real = ([None] * 10 if v is None else list(np.ravel(v)) for v in pair)
            if len(nominal) != 10 or len(real) != 10:
                raise ValueError(f"`uncertain[{key!r}]` needs two 10-vectors (or None).")
        else:
            link = key.rsplit(".", 1)[0]
            if link in chain.frames and chain.frames[link][0] < 0:
                raise ValueError(
                    f"Link {link!r} is fixed to the base: its inertia does not enter the "
                    "dynamics, so it cannot be an uncertain parameter."
                )
            close = difflib.get_close_matches(key, list(defaults) + list(groups), n=3)
            raise ValueError(
                f"Unknown parameter {key!r} in `uncertain`"
                + (f"; did you mean {close}?" if close else ".")
                + " Names: '<link>.m', '<link>.mcx', ..., '<link>.izz', '<payload>.m', ..."
                " 'd1'..'dk', 'fc1'..'fck'."
            )
        for name, nom, re in zip(names, nominal, real, strict=True):
            pairs[name] = (
                defaults[name] if nom is None else float(nom),
                defaults[name] if re is None else float(re),
            )
            for label, value in zip(("nominal", "real"), pairs[name], strict=True):
                _check_magnitude(f"The {label} value of `uncertain[{name!r}]`", value)
    return pairs


def _check_physical(path, pairs, defaults, chain: Chain, payloads) -> None:
    """Refuse uncertain values no robot has, at the nominal and at the real end, naming
    the URDF: a body that is not a rigid body (`body_problem`: a negative mass, say) or
    negative friction; a mass matrix may stay positive definite with them, and the run
    would go on."""
    groups = {link: parameter_names(link) for link in chain.link_names}
    groups |= {p.name: parameter_names(p.name) for p in payloads}
    for end, label in enumerate(("nominal", "real")):
        for body, names in groups.items():
            if not any(n in pairs for n in names):
                continue
            problem = body_problem(
                [pairs[n][end] if n in pairs else defaults[n] for n in names]
            )
            if problem:
                given = {n: pairs[n][end] for n in names if n in pairs}
                raise ValueError(
                    f"The robot of {path} is refused: the {label} values of body {body!r} "
                    f"are not a rigid body's: {problem} (uncertain {label} values {given})."
                )
        for name, pair in pairs.items():
            if name[0] in "df" and "." not in name and pair[end] < 0:
                raise ValueError(
                    f"The robot of {path} is refused: the {label} value of "
                    f"`uncertain[{name!r}]` is a friction coefficient: it must be >= 0 "
                    f"(D >= 0), got {pair[end]:g}."
                )


def _check_magnitude(label: str, value: float) -> None:
    """Refuse a value no robot has (the URDF's own values are held to the same bound):
    past it, ``M(q)``'s rounding swamps its smallest eigenvalue and the checks would
    blame the dynamics instead of the value."""
    if not abs(value) <= MAX_MAGNITUDE:
        raise ValueError(
            f"{label} must be finite and at most {MAX_MAGNITUDE:g} in magnitude, got {value:g}."
        )


def _body_parameters_fn(chain: Chain, payloads):
    """``params -> (k, 10)`` body parameters: links through their constant maps, plus
    payloads through ``T_body,frame T_frame,payload``."""
    names = [parameter_names(link) for link in chain.link_names]
    maps, bodies = list(chain.link_maps), list(chain.link_body)
    for p in payloads:
        body, offset = chain.frames[p.frame]
        names.append(parameter_names(p.name))
        maps.append(transform_matrix(offset @ p.pose()))
        bodies.append(body)
    members = [[i for i, b in enumerate(bodies) if b == body] for body in range(chain.dof)]

    def body_parameters(params):
        # The constant maps as their nonzero entries, multiplies and adds: under vmap a
        # sum over a 10 x 10 map is a reduction kernel of its own, and most entries of
        # a link's or a payload's map are zero.
        dtype = jnp.result_type(*(params[n] for n in names[0]))
        rows = []
        for member in members:
            entries = [[] for _ in range(10)]
            for i in member:
                for r, c in zip(*np.nonzero(maps[i]), strict=True):
                    value = params[names[i][c]]
                    entries[r].append(value if maps[i][r, c] == 1.0 else maps[i][r, c] * value)
            rows.append(
                jnp.stack([_add(terms) if terms else jnp.zeros((), dtype) for terms in entries])
            )
        return jnp.stack(rows)

    return body_parameters


def _smoothed_sign_over_speed(v, eps):
    """``tanh(v / eps) / v``, smooth and even, ``1 / eps`` at ``v = 0`` (series there)."""
    x = v / eps
    small = jnp.abs(x) < 1e-4
    safe = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - x**2 / 3.0, jnp.tanh(safe) / safe) / eps


def _damping_fn(k: int, friction: Friction):
    """``D(q, q', params) = diag(d_j + fc_j tanh(q'_j / eps) / q'_j)`` (`Friction`)."""
    coulomb = friction.coulomb is not None
    eps = float(friction.smoothing)
    if not eps > 0:
        raise ValueError(f"`Friction.smoothing` must be positive, got {eps!r}.")

    def damping(q, qdot, params):
        del q
        diagonal = jnp.stack([params[f"d{j + 1}"] for j in range(k)])
        if coulomb:
            fc = jnp.stack([params[f"fc{j + 1}"] for j in range(k)])
            diagonal = diagonal + fc * _smoothed_sign_over_speed(qdot, eps)
        return jnp.diag(diagonal).astype(qdot.dtype)

    return damping
