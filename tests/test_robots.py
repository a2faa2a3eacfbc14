"""Robots from URDF against Pinocchio: mass matrix, gravity, Coriolis, inverse
dynamics, inertial-parameter order, with and without a payload; phadapt's own chains
against Pinocchio models built by hand; bad input."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="the robot tests compare against Pinocchio")

from helpers import check_jit, robot_path  # noqa: E402

import phadapt  # noqa: E402
from phadapt._systems import RobotDynamics  # noqa: E402
from phadapt._systems._affine import affine_by_structure, check_by_hessians  # noqa: E402
from phadapt.robots import (  # noqa: E402
    Friction,
    Payload,
    from_com,
    load_robot,
    parameter_names,
    pose_from_xyz_rpy,
    transform,
)

N_SAMPLES = 50
TOL = 1e-10


ROBOTS = {
    "panda": dict(
        path="panda_description/urdf/panda.urdf",
        locked={"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.035},
        tip="panda_link8",
        payload=Payload(
            "panda_link8",
            mass=0.8,
            com=(0.01, -0.02, 0.06),
            inertia=(2e-3, 1e-4, 3e-3, -2e-4, 5e-5, 1.5e-3),
            origin=pose_from_xyz_rpy((0.0, 0.0, 0.01), (0.0, 0.0, -np.pi / 4)),
        ),
    ),
    "ur5": dict(
        path="ur_description/urdf/ur5_robot.urdf",
        locked={},
        tip="tool0",
        payload=Payload("tool0", mass=1.5, com=(0.0, 0.03, 0.08)),
    ),
    "kinova": dict(
        path="kinova_description/robots/kinova.urdf",
        locked={},
        tip="j2s6s200_end_effector",
        payload=Payload(
            "j2s6s200_end_effector", mass=0.4, com=(0.02, 0.0, 0.03), inertia=np.eye(3) * 1e-3
        ),
    ),
}


def _pin_models(spec):
    """Pinocchio's reduced model without and with the payload (same URDF, same locks)."""
    full = pin.buildModelFromUrdf(robot_path(spec["path"]))
    reference = pin.neutral(full)
    ids = [full.getJointId(n) for n in spec["locked"]]
    for name, value in spec["locked"].items():
        reference[full.idx_qs[full.getJointId(name)]] = value
    bare = pin.buildReducedModel(full, ids, reference) if ids else full
    loaded = bare.copy()
    p = spec["payload"]
    frame = loaded.frames[loaded.getFrameId(p.frame)]
    pose = p.pose()
    inertia = pin.Inertia(p.mass, np.asarray(p.com, float), _com_inertia(p))
    loaded.appendBodyToJoint(
        frame.parentJoint, inertia, frame.placement * pin.SE3(pose[:3, :3], pose[:3, 3])
    )
    return bare, loaded


def _com_inertia(p: Payload) -> np.ndarray:
    if p.inertia is None:
        return np.zeros((3, 3))
    a = np.asarray(p.inertia, float)
    if a.shape == (3, 3):
        return a
    ixx, ixy, iyy, ixz, iyz, izz = a
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _pin_reference(model, qs, vs, accs):
    data = model.createData()
    out = {"M": [], "g": [], "c": [], "tau": []}
    for q, v, a in zip(qs, vs, accs, strict=True):
        qp = pin.integrate(model, pin.neutral(model), q)  # continuous joints: (cos, sin)
        mass = pin.crba(model, data, qp)
        out["M"].append(np.triu(mass) + np.triu(mass, 1).T)
        g = pin.computeGeneralizedGravity(model, data, qp).copy()
        out["g"].append(g)
        out["c"].append(pin.rnea(model, data, qp, v, np.zeros_like(v)) - g)
        out["tau"].append(pin.rnea(model, data, qp, v, a).copy())
    return {k: np.asarray(v) for k, v in out.items()}


def _relative_error(a, b) -> float:
    """Max over samples of ``max|a - b| / max|b|``."""
    axes = tuple(range(1, b.ndim))
    return float(np.max(np.max(np.abs(a - b), axis=axes) / np.max(np.abs(b), axis=axes)))


def _batched_dynamics(system):
    """M, rho, C q', M q'' + C q' + rho at a batch of samples, parameters traced."""

    def one(theta, q, v, a):
        mass = system.mass(q, theta)
        g = system.rho(q, theta)
        c = phadapt.coriolis(system, theta, q, v, v)
        return {"M": mass, "g": g, "c": c, "tau": mass @ a + c + g}

    return check_jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


# The catalog's arms have 6 and 7 joints: slow to build and compile. The 2-3 joint chains
# against Pinocchio below (and the double pendulum's URDF) stay in the fast tier.
@pytest.fixture(
    scope="module",
    params=[pytest.param(name, marks=pytest.mark.slow) for name in sorted(ROBOTS)],
)
def robot(request):
    spec = ROBOTS[request.param]
    model = load_robot(
        robot_path(spec["path"]),
        locked_joints=spec["locked"],
        tip_link=spec["tip"],
        payload=spec["payload"],
        # nominal: no payload; real: the payload as stated.
        uncertain={"payload": (np.zeros(10), None)},
    )
    return request.param, spec, model


def test_against_pinocchio(robot):
    name, spec, model = robot
    bare, loaded = _pin_models(spec)
    system = model.system
    k = system.dof
    assert k == bare.nv
    assert model.chain.joint_names == tuple(bare.names[1:])
    rng = np.random.default_rng(12)
    qs = rng.uniform(-np.pi, np.pi, (N_SAMPLES, k))
    vs, accs = rng.normal(size=(2, N_SAMPLES, k))
    evaluate = _batched_dynamics(system)
    errors = {}
    for label, theta, reference_model in (
        ("bare", system.nominal, bare),
        ("payload", system.real, loaded),
    ):
        ours = jax.tree.map(np.asarray, evaluate(theta, *map(jnp.asarray, (qs, vs, accs))))
        reference = _pin_reference(reference_model, qs, vs, accs)
        for quantity in ours:
            errors[label, quantity] = _relative_error(ours[quantity], reference[quantity])
    print("\n", name, {f"{a}/{b}": f"{e:.1e}" for (a, b), e in errors.items()})
    assert max(errors.values()) < TOL, errors


def _pin_mass(model, q):
    qp = pin.integrate(model, pin.neutral(model), q)
    mass = pin.crba(model, model.createData(), qp)
    return np.triu(mass) + np.triu(mass, 1).T


def test_inertial_torque_against_pinocchio(robot):
    """The one-recursion model terms of (30), ``M a + M'[u] w - 1/2 d/dq (u^T M u) + rho``:
    at ``w = u`` they are the inverse dynamics ``M a + C(q, u) u + g``, Pinocchio's
    ``rnea(q, u, a)``; for another ``w`` they gain ``M'[u] (w - u)``, against central
    differences of Pinocchio's ``crba`` along ``u``. With and without the payload."""
    _, spec, model = robot
    bare, loaded = _pin_models(spec)
    system = model.system
    k = system.dof
    assert system.fast_paths.inertial_torque is not None
    torque = check_jit(system.fast_paths.inertial_torque)
    rng = np.random.default_rng(31)
    h = 1e-6
    for theta, reference in ((system.nominal, bare), (system.real, loaded)):
        data = reference.createData()
        params = system.params(theta)
        for _ in range(10):
            q, u, a, w = rng.uniform(-np.pi, np.pi, k), *rng.normal(size=(3, k))
            qp = pin.integrate(reference, pin.neutral(reference), q)
            tau = pin.rnea(reference, data, qp, u, a).copy()
            ours = np.asarray(torque(*map(jnp.asarray, (q, a, u, u)), params))
            np.testing.assert_allclose(ours, tau, rtol=0, atol=1e-10 * np.abs(tau).max())

            rate = (_pin_mass(reference, q + h * u) - _pin_mass(reference, q - h * u)) / (2 * h)
            expected = tau + rate @ (w - u)
            ours = np.asarray(torque(*map(jnp.asarray, (q, a, u, w)), params))
            np.testing.assert_allclose(
                ours, expected, rtol=0, atol=1e-7 * np.abs(expected).max()
            )


def test_inertial_parameter_order(robot):
    """Body parameters (links merged, payload added) are Pinocchio's body inertias, in
    ``toDynamicParameters()`` order."""
    _, spec, model = robot
    bare, loaded = _pin_models(spec)
    system = model.system
    for theta, reference in ((system.nominal, bare), (system.real, loaded)):
        ours = np.asarray(model.body_parameters(system.params(theta)))
        theirs = np.stack(
            [reference.inertias[j].toDynamicParameters() for j in range(1, reference.njoints)]
        )
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12 * np.abs(theirs).max())


def test_tool_frame(robot):
    _, spec, model = robot
    bare, _ = _pin_models(spec)
    data = bare.createData()
    q = np.random.default_rng(3).uniform(-2, 2, bare.nv)
    pin.framesForwardKinematics(bare, data, pin.integrate(bare, pin.neutral(bare), q))
    theirs = data.oMf[bare.getFrameId(spec["tip"])].homogeneous
    ours = np.asarray(model.frame_pose(jnp.asarray(q), spec["tip"]))
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    assert model.chain.tip_link == spec["tip"]


def test_parameters_match_pinocchio_inertia():
    rng = np.random.default_rng(0)
    mass, com = 1.7, rng.normal(size=3)
    a = rng.normal(size=(3, 3))
    inertia = a @ a.T + np.eye(3)
    expected = pin.Inertia(mass, com, inertia)
    np.testing.assert_allclose(
        from_com(mass, com, inertia), expected.toDynamicParameters(), atol=1e-14
    )
    rotation = pin.utils.rotate("x", 0.4) @ pin.utils.rotate("z", -1.1)
    translation = rng.normal(size=3)
    moved = pin.SE3(rotation, translation).act(expected).toDynamicParameters()
    ours = transform(from_com(mass, com, inertia), rotation, translation)
    np.testing.assert_allclose(ours, moved, atol=1e-13)
    assert parameter_names("panda_link7")[:2] == ("panda_link7.m", "panda_link7.mcx")


# -- phadapt's own chains against Pinocchio models built by hand --------------------------


def _pin_planar_chain(k, params, gravity):
    """Joints about z, link i along x (length l_i), COM at r_i, inertia I_i about z."""
    model = pin.Model()
    model.gravity.linear = np.array([0.0, -gravity, 0.0])
    parent = 0
    for i in range(k):
        offset = np.array([params[f"l{i}"] if i else 0.0, 0.0, 0.0])
        parent = model.addJoint(
            parent, pin.JointModelRZ(), pin.SE3(np.eye(3), offset), f"j{i + 1}"
        )
        inertia = np.diag([0.1, 0.1, params[f"I{i + 1}"]])
        body = pin.Inertia(
            params[f"m{i + 1}"], np.array([params[f"r{i + 1}"], 0.0, 0.0]), inertia
        )
        model.appendBodyToJoint(parent, body, pin.SE3.Identity())
    return model


@pytest.mark.parametrize(
    "system, gravity",
    [
        (phadapt.planar_chain(2), 0.0),
        (
            phadapt.planar_chain(3, constants={"l1": 0.7, "l2": 0.5, "r3": 0.3}, gravity=9.81),
            9.81,
        ),
        (phadapt.vertical_2r(), 9.81),
    ],
    ids=["planar_chain2", "planar_chain3", "vertical_2r"],
)
def test_builtin_chains_match_pinocchio(system, gravity):
    k = system.dof
    params = {n: float(v) for n, v in system.params(system.real).items()}
    model = _pin_planar_chain(k, params, gravity)
    rng = np.random.default_rng(5)
    qs, vs, accs = rng.normal(size=(3, 5, k))
    ours = _batched_dynamics(system)(system.real, *map(jnp.asarray, (qs, vs, accs)))
    reference = _pin_reference(model, qs, vs, accs)
    for quantity, value in ours.items():
        np.testing.assert_allclose(value, reference[quantity], rtol=0, atol=1e-12)


# -- assumption A.4 ------------------------------------------------------------------------


@pytest.mark.slow
def test_affine_check_on_panda_payload():
    spec = ROBOTS["panda"]
    system = load_robot(
        robot_path(spec["path"]),
        locked_joints=spec["locked"],
        payload=spec["payload"],
        friction=Friction(viscous=0.1, coulomb=0.2),
        uncertain={
            "panda_link7": (None, None),
            "payload": (np.zeros(10), None),
            "d3": (0.0, 0.5),
            "fc2": (0.0, 0.3),
        },
    ).system
    assert system.num_parameters == 22
    # Proved by the structure of the recursion (link and payload inertias, friction)...
    assert affine_by_structure(system)
    # ...and the Hessians at sample points agree.
    check_by_hessians(system)


def test_affine_check_catches_nonlinearity():
    system = phadapt.planar_chain(
        2,
        uncertain={"m1": (1.2, 1.0), "l1": (1.0, 1.1)},
        constants={"m2": 1.0, "d1": 0.0, "d2": 0.0},
    )
    with pytest.raises(ValueError, match=r"not affine.*'l1'"):
        phadapt.check_affine(system)
    phadapt.check_affine(phadapt.vertical_2r())


# -- friction ------------------------------------------------------------------------------


@pytest.mark.slow
def test_friction_is_dissipative_smoothed_coulomb():
    spec = ROBOTS["ur5"]
    system = load_robot(
        robot_path(spec["path"]),
        friction=Friction(
            viscous={"elbow_joint": 0.4}, coulomb=(0.1, 0.2, 0.3, 0.0, 0.0, 0.5), smoothing=0.05
        ),
    ).system
    qdot = jnp.asarray([0.0, 1e-7, -0.3, 2.0, 0.0, -1e-3])
    damping = np.asarray(system.damping_matrix(jnp.zeros(6), qdot, system.nominal))
    fc = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.5])
    d = np.array([0.0, 0.0, 0.4, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(damping @ qdot, d * qdot + fc * np.tanh(qdot / 0.05), atol=1e-15)
    assert np.all(np.diag(damping) >= 0) and np.allclose(damping, np.diag(np.diag(damping)))
    grad = jax.grad(
        lambda v: jnp.sum(system.damping_matrix(jnp.zeros(6), v, system.nominal) @ v)
    )(qdot)
    assert np.all(np.isfinite(grad))


# -- bad input ------------------------------------------------------------------------------


def test_bad_input():
    panda = robot_path(ROBOTS["panda"]["path"])
    with pytest.raises(ValueError, match="Not a serial chain.*panda_finger_joint1"):
        load_robot(panda)
    locked = ROBOTS["panda"]["locked"]
    with pytest.raises(ValueError, match="Unknown joint.*panda_finger_joint3"):
        load_robot(panda, locked_joints={"panda_finger_joint3": 0.0})
    with pytest.raises(ValueError, match="Unknown `tip_link`.*panda_link9"):
        load_robot(panda, locked_joints=locked, tip_link="panda_link9")
    with pytest.raises(ValueError, match="Unknown parameter 'panda_link7.mass'"):
        load_robot(panda, locked_joints=locked, uncertain={"panda_link7.mass": (1.0, 1.1)})
    with pytest.raises(ValueError, match="fixed to the base"):
        load_robot(panda, locked_joints=locked, uncertain={"panda_link0.m": (1.0, 1.1)})
    with pytest.raises(ValueError, match="Payload frame 'panda_link88'"):
        load_robot(panda, locked_joints=locked, payload=Payload("panda_link88", 1.0))
    with pytest.raises(ValueError, match="cannot be locked"):
        load_robot(panda, locked_joints={**locked, "panda_joint8": 0.0})


URDF_FLOATING = """<robot name="r">
  <link name="a"/><link name="b"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <link name="c"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <joint name="free" type="floating"><parent link="a"/><child link="b"/></joint>
  <joint name="hinge" type="continuous"><parent link="b"/><child link="c"/><axis xyz="0 1 0"/></joint>
</robot>"""


def test_floating_joint_and_base_link(tmp_path: pathlib.Path):
    path = tmp_path / "floating.urdf"
    path.write_text(URDF_FLOATING)
    with pytest.raises(ValueError, match="'free' is floating"):
        load_robot(path)
    with pytest.raises(ValueError, match="between the URDF root and `base_link`"):
        load_robot(path, base_link="b")


def test_mass_action_against_pinocchio(robot):
    """The O(k) mass action (Featherstone Sec. 5.3) and its closed-form tangent equal
    ``M(q) v`` and its autodiff derivatives, and Pinocchio's ``crba(q) v``."""
    _, spec, model = robot
    _, loaded = _pin_models(spec)
    data = loaded.createData()
    system = model.system
    params = system.params(system.real)
    action, mass = system.fast_paths.mass_action, system.mass_matrix
    rng = np.random.default_rng(5)
    for _ in range(10):
        q, v, u, w = map(jnp.asarray, rng.normal(size=(4, system.dof)))
        crba = pin.crba(loaded, data, pin.integrate(loaded, pin.neutral(loaded), np.asarray(q)))
        reference = (np.triu(crba) + np.triu(crba, 1).T) @ np.asarray(v)
        ours = action(q, v, params)
        scale = np.abs(reference).max()
        assert np.abs(ours - reference).max() < TOL * scale
        assert np.abs(ours - mass(q, params) @ v).max() < TOL * scale
        rate = jax.jvp(lambda q_, v=v: action(q_, v, params), (q,), (u,))[1]
        generic = jax.jvp(lambda q_, v=v: mass(q_, params) @ v, (q,), (u,))[1]
        assert np.abs(rate - generic).max() < TOL * np.abs(generic).max()
        grad = jax.grad(lambda q_, v=v, w=w: w @ action(q_, v, params))(q)
        generic = jax.grad(lambda q_, v=v, w=w: w @ mass(q_, params) @ v)(q)
        assert np.abs(grad - generic).max() < TOL * np.abs(generic).max()


@pytest.mark.slow
def test_prismatic_joint_mass_action():
    """A Panda finger left moving (a prismatic 8th joint): M, the mass action and its
    tangent, rho against Pinocchio and autodiff."""
    path = robot_path(ROBOTS["panda"]["path"])
    locked = {"panda_finger_joint2": 0.03}
    model = load_robot(path, locked_joints=locked, tip_link="panda_leftfinger")
    system = model.system
    assert model.chain.joint_types[-1] == "prismatic"
    full = pin.buildModelFromUrdf(path)
    reference = pin.neutral(full)
    reference[full.idx_qs[full.getJointId("panda_finger_joint2")]] = 0.03
    reduced = pin.buildReducedModel(full, [full.getJointId("panda_finger_joint2")], reference)
    data = reduced.createData()
    params = system.params(system.real)
    rng = np.random.default_rng(8)
    for _ in range(5):
        q, v, u = map(jnp.asarray, rng.normal(size=(3, system.dof)))
        crba = pin.crba(reduced, data, np.asarray(q))
        crba = np.triu(crba) + np.triu(crba, 1).T
        gravity = pin.computeGeneralizedGravity(reduced, data, np.asarray(q))
        np.testing.assert_allclose(
            system.mass(q, system.real), crba, atol=TOL * np.abs(crba).max()
        )
        np.testing.assert_allclose(
            system.fast_paths.mass_action(q, v, params),
            crba @ v,
            atol=TOL * np.abs(crba @ v).max(),
        )
        np.testing.assert_allclose(
            system.rho(q, system.real), gravity, atol=TOL * np.abs(gravity).max()
        )
        rate = jax.jvp(
            lambda q_, v=v: system.fast_paths.mass_action(q_, v, params), (q,), (u,)
        )[1]
        generic = jax.jvp(lambda q_, v=v: system.mass(q_, system.real) @ v, (q,), (u,))[1]
        np.testing.assert_allclose(rate, generic, atol=TOL * np.abs(generic).max())


@pytest.mark.slow
def test_recursive_closed_loop_equals_generic():
    """The closed-loop right-hand side with the mass action, the written-out kinetic
    gradients and parameter covector (``recursive=True``) equals the generic one that
    differentiates ``M(q)`` (``recursive=False``), and so do the regressor (31) and both
    adaptive laws' inputs and estimate rates (PH and Slotine-Li)."""
    from phadapt._controllers._ph import regressor
    from phadapt._sim import initial_state
    from phadapt._sim._closed_loop import vector_field

    spec = ROBOTS["panda"]
    common = dict(
        locked_joints=spec["locked"],
        tip_link=spec["tip"],
        payload=spec["payload"],
        uncertain={"payload": (np.zeros(10), None)},
        friction=0.3,
    )
    fast = load_robot(robot_path(spec["path"]), **common).system
    generic = load_robot(robot_path(spec["path"]), recursive=False, **common).system
    assert fast.fast_paths.mass_action is not None and generic.fast_paths.mass_action is None
    assert (
        fast.fast_paths.inertia_covector is not None
        and generic.fast_paths.inertia_covector is None
    )
    assert (
        fast.fast_paths.inertial_torque is not None
        and generic.fast_paths.inertial_torque is None
    )
    k = fast.dof
    trajectory = phadapt.Sinusoid(
        amplitude=0.3 * np.ones(k), frequency=0.5 * np.ones(k), offset=np.zeros(k)
    )
    gains = phadapt.Gains.diagonal(
        kp=20.0 * np.ones(k), kd=5.0 * np.ones(k), ka=0.5 * np.ones(10)
    )
    rng = np.random.default_rng(2)
    pair = (fast, generic)
    for law in (phadapt.SlotineLi, phadapt.AdaptivePH):
        loops = [law(s, trajectory, gains) for s in pair]
        controls = [
            check_jit(lambda t, q, y, z, s=s, c=c: c.control(s, t, q, y, z))
            for s, c in zip(pair, loops, strict=True)
        ]
        for _ in range(3):
            q, y = (jnp.asarray(rng.normal(size=k)) for _ in range(2))
            zhat, t = jnp.asarray(0.1 * rng.normal(size=10)), float(rng.uniform(0, 3))
            (u_fast, z_fast), (u_generic, z_generic) = (c(t, q, y, zhat) for c in controls)
            np.testing.assert_allclose(
                u_fast, u_generic, rtol=0, atol=1e-12 * abs(u_generic).max()
            )
            np.testing.assert_allclose(
                z_fast, z_generic, rtol=0, atol=1e-12 * abs(z_generic).max()
            )
    x0 = initial_state(fast, loops[0], trajectory(0.0) + 0.01, None, None)
    fields = [
        check_jit(lambda t, x, s=s, c=c: vector_field(t, x, (s, c)))
        for s, c in zip(pair, loops, strict=True)
    ]
    regressors = [
        check_jit(lambda t, q, y, s=s: regressor(s, trajectory, gains, t, q, y)) for s in pair
    ]
    for _ in range(5):
        x = x0 + 0.3 * jnp.asarray(rng.normal(size=x0.shape))
        t = float(rng.uniform(0, 3))
        f_fast, f_generic = (f(t, x) for f in fields)
        assert jnp.max(jnp.abs(f_fast - f_generic)) < 1e-12 * jnp.max(jnp.abs(f_generic))
        q, y = x[:k], x[k : 2 * k]
        d_fast, d_generic = (r(t, q, y) for r in regressors)
        assert jnp.max(jnp.abs(d_fast - d_generic)) < 1e-12 * jnp.max(jnp.abs(d_generic))


def test_written_out_derivatives_against_pinocchio_and_autodiff(robot):
    """The chain's written-out derivatives: ``d/dq (x^T M y)`` against autodiff of
    ``M(q)``; the parameter covector of ``x^T (M a + C(q, v) v + g)`` against Pinocchio's
    joint-torque regressor contracted with ``x`` (body parameters), and the covector of
    every kind of term against autodiff (``inertia_covector_autodiff``) in the named
    parameters; the transpose of ``to_base`` against ``jax.linear_transpose``."""
    from phadapt._robots import _kinematics as kin
    from phadapt._systems import inertia_covector_autodiff

    _, spec, model = robot
    system, chain, k = model.system, model.chain, model.system.dof
    _, loaded = _pin_models(spec)
    data = loaded.createData()
    params = system.params(system.real)
    bodies = model.body_parameters(params)

    @check_jit
    def form_gradients(q, x, y):
        def form(r, a, b):
            return a @ kin.mass_matrix(chain, r, bodies) @ b

        return jax.grad(form)(q, x, y), jax.grad(form)(q, x, x)

    @check_jit
    def christoffel_covector(q, x, v, a):
        # x^T C(q, v) v = x^T M'[v] v - 1/2 v^T M'[x] v (Christoffel, as Pinocchio's rnea)
        rates = ((x, v, v), (v, x, -0.5 * v))
        return kin.inertia_covector(chain, q, products=((x, a),), rates=rates, gravity=x)

    @check_jit
    def covectors(q, x, y, v, a, g):
        products, rates = ((x, a),), ((x, v, y), (y, x, g))
        given = system.fast_paths.inertia_covector(q, products, rates, g, params)
        return given, inertia_covector_autodiff(system, q, products, rates, g, params)

    @check_jit
    def transposes(q, c0):
        rotations, positions = kin.body_poses(chain, q)
        (transposed,) = jax.linear_transpose(
            lambda b: kin.to_base(b, rotations, positions),
            jax.ShapeDtypeStruct((k, 10), q.dtype),
        )(c0)
        return kin.from_base_covector(c0, rotations, positions), transposed

    rng = np.random.default_rng(21)
    for _ in range(3):
        q, x, y, v, a, g = (jnp.asarray(rng.normal(size=k)) for _ in range(6))
        distinct, equal = form_gradients(q, x, y)
        for given, want in (
            (system.fast_paths.mass_form_gradient(q, x, y, params), distinct),
            (system.fast_paths.mass_form_gradient(q, x, x, params), equal),
        ):
            np.testing.assert_allclose(given, want, rtol=0, atol=1e-12 * np.abs(want).max())
        qp = pin.integrate(loaded, pin.neutral(loaded), np.asarray(q))
        regressor = pin.computeJointTorqueRegressor(
            loaded, data, qp, np.asarray(v), np.asarray(a)
        )
        theirs = (np.asarray(x) @ regressor).reshape(k, 10)
        ours = christoffel_covector(q, x, v, a)
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10 * np.abs(theirs).max())
        given, want = covectors(q, x, y, v, a, g)
        scale = max(abs(float(w)) for w in want.values())
        for name in system.parameter_names:
            assert abs(float(given[name] - want[name])) < 1e-11 * scale, name
        mine, transposed = transposes(q, jnp.asarray(rng.normal(size=(k, 10))))
        np.testing.assert_allclose(mine, transposed, rtol=0, atol=1e-12)


def test_bilinear_covector_is_the_inertia_form():
    from phadapt._robots._kinematics import bilinear_covector, inertia_apply

    rng = np.random.default_rng(5)
    a, b = (jnp.asarray(rng.normal(size=(4, 6))) for _ in range(2))
    pi = jnp.asarray(rng.normal(size=(4, 10)))
    lhs = jnp.sum(bilinear_covector(a, b) * pi, -1)
    np.testing.assert_allclose(lhs, jnp.sum(a * inertia_apply(pi, b), -1), rtol=1e-13)
    np.testing.assert_allclose(bilinear_covector(a, b), bilinear_covector(b, a), rtol=1e-15)


def test_written_out_derivatives_must_be_right():
    """A wrong `mass_form_gradient`, `inertia_covector` or `inertial_torque` is refused
    when the system is built (checked against the system's own M and V); a right
    `inertial_torque` gives the law's input of the generic path."""

    def mass(q, p):
        return p["m"] * jnp.diag(jnp.stack([2.0 + jnp.cos(q[1]), 1.0])) + 0.1 * jnp.eye(2)

    def energy(q, p):
        return p["m"] * 9.81 * jnp.sin(q[0])

    def form_gradient(q, x, y, p):
        return jnp.stack([0.0 * q[0], -p["m"] * jnp.sin(q[1]) * x[0] * y[0]])

    def covector(q, products, rates, gravity, p):
        del p
        value = 0.0
        for x, y in products:
            value = value + x @ (jnp.diag(jnp.stack([2.0 + jnp.cos(q[1]), 1.0])) @ y)
        for x, u, y in rates:
            value = value + x[0] * y[0] * (-jnp.sin(q[1]) * u[1])
        value = value + 9.81 * jnp.cos(q[0]) * gravity[0]
        return {"m": value}

    def build(**hooks):
        return phadapt.MechanicalSystem(
            mass, 2, {"m": (1.0, 2.0)}, potential=energy, fast_paths=RobotDynamics(**hooks)
        )

    system = build(mass_form_gradient=form_gradient, inertia_covector=covector)
    theta = system.nominal
    q, v = jnp.asarray([0.3, -0.7]), jnp.asarray([0.4, 1.1])
    from phadapt._controllers._ph import regressor, regressor_transpose

    trajectory = phadapt.Sinusoid(
        amplitude=np.ones(2), frequency=np.ones(2), offset=np.zeros(2)
    )
    gains = phadapt.Gains.diagonal(kp=np.ones(2), kd=np.ones(2), ka=np.ones(1))
    full = regressor(system, trajectory, gains, 0.4, q, v)
    np.testing.assert_allclose(
        regressor_transpose(system, trajectory, 0.4, q, v, v, theta), full.T @ v, rtol=1e-12
    )
    with pytest.raises(ValueError, match="mass_form_gradient"):
        build(mass_form_gradient=lambda q, x, y, p: 2.0 * form_gradient(q, x, y, p))
    with pytest.raises(ValueError, match="inertia_covector"):
        build(inertia_covector=lambda *a: {"m": 1.01 * covector(*a)["m"]})

    def inertial_torque(q, a, u, w, p):
        # M a + M'[u] w - 1/2 d/dq (u^T M u) + rho, by autodiff of the same M and V
        rate = jax.jvp(lambda r: mass(r, p), (q,), (u,))[1]
        kinetic = jax.grad(lambda r: u @ mass(r, p) @ u)(q)
        return mass(q, p) @ a + rate @ w - 0.5 * kinetic + jax.grad(energy)(q, p)

    fused = build(inertial_torque=inertial_torque)
    np.testing.assert_allclose(
        phadapt.AdaptivePH(fused, trajectory, gains).control(fused, 0.4, q, v, theta)[0],
        phadapt.AdaptivePH(system, trajectory, gains).control(system, 0.4, q, v, theta)[0],
        rtol=1e-12,
    )
    with pytest.raises(ValueError, match="inertial_torque"):
        build(inertial_torque=lambda q, a, u, w, p: inertial_torque(q, a, u, 1.1 * w, p))


@pytest.mark.slow
def test_written_out_lyapunov_rate_on_a_robot():
    """On a chain with a mass action, the PH law's written-out H (36) and its rate equal
    a JVP of `lyapunov` along the field (which differentiates ``M(q)^{-1}``)."""
    from phadapt._sim import initial_state
    from phadapt._sim._closed_loop import lyapunov, observe, vector_field

    case = phadapt.case("panda", joints=3)
    system = case.system
    assert system.fast_paths.mass_action is not None
    controller = phadapt.AdaptivePH(system, case.trajectory, case.gains)
    x0 = initial_state(system, controller, case.trajectory(0.0) + 0.05, None, None)

    @check_jit
    def both(t, x):
        xdot = vector_field(t, x, (system, controller))
        reference = jax.jvp(
            lambda t_, x_: lyapunov(t_, x_, system, controller), (t, x), (jnp.ones(()), xdot)
        )
        obs = observe(t, x, system, controller)
        return (obs.lyapunov, obs.lyapunov_rate), reference

    rng = np.random.default_rng(8)
    for _ in range(3):
        x = x0 + 0.2 * jnp.asarray(rng.normal(size=x0.shape))
        (value, rate), (value_ref, rate_ref) = both(jnp.asarray(rng.uniform(0, 3)), x)
        assert abs(float(value - value_ref)) <= 1e-13 * abs(float(value_ref))
        assert abs(float(rate - rate_ref)) <= 1e-12 * abs(float(rate_ref))


@pytest.mark.slow
def test_large_right_hand_sides_keep_the_stage_loop():
    """`fast_solver` unrolls the stages of a small right-hand side, keeps diffrax's own
    loop for one of more than `UNROLL_MAX_EQUATIONS` equations (the Panda's adaptive loop)."""
    from phadapt._sim import UnrolledERK, fast_solver, initial_state
    from phadapt._sim._closed_loop import vector_field
    from phadapt._sim._integrators import UNROLL_MAX_EQUATIONS, _num_equations

    case = phadapt.case("panda")
    small = phadapt.case("planar_2r")
    for c, unrolled in ((case, False), (small, True)):
        law = phadapt.AdaptivePH(c.system, c.trajectory, c.gains)
        x0 = initial_state(c.system, law, c.trajectory(0.0), None, None)
        args = (c.system, law)
        chosen = fast_solver(diffrax_tsit5(), vector_field, 0.0, x0, args)
        assert isinstance(chosen, UnrolledERK) is unrolled
        count = _num_equations(jax.make_jaxpr(vector_field)(0.0, x0, args).jaxpr)
        assert (count <= UNROLL_MAX_EQUATIONS) is unrolled


def diffrax_tsit5():
    import diffrax

    return diffrax.Tsit5()


def test_mass_action_must_equal_the_mass_matrix():
    def mass(q, p):
        return p["m"] * jnp.eye(2) + 0 * q[0]

    def build(action):
        return phadapt.MechanicalSystem(
            mass, 2, {"m": (1.0, 2.0)}, fast_paths=RobotDynamics(mass_action=action)
        )

    build(lambda q, v, p: p["m"] * v)
    with pytest.raises(ValueError, match="mass_action"):
        build(lambda q, v, p: 2 * v)
    with pytest.raises(ValueError, match="fast_paths"):
        phadapt.MechanicalSystem(mass, 2, {"m": (1.0, 2.0)}, fast_paths=lambda q, v, p: v)
    with pytest.raises(ValueError, match="mass_action"):
        RobotDynamics(mass_action=1.0)


# Serial arms of other makers from the same maintained package, each as its URDF comes
# (default base and tip), so that `load_robot` is checked beyond the catalog's three:
# continuous joints, fixed links between joints, other inertia conventions.
MORE_ARMS = {
    "ur3": "ur_description/urdf/ur3_robot.urdf",
    "xarm7": "xarm_description/urdf/xarm7.urdf",
    "so101": "so_arm_description/urdf/so101.urdf",
    "talos_left_arm": "talos_data/robots/talos_left_arm.urdf",
    "double_pendulum": "double_pendulum_description/urdf/double_pendulum_continuous.urdf",
}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(name, marks=[pytest.mark.slow] * (name != "double_pendulum"))
        for name in sorted(MORE_ARMS)
    ],
)
def test_more_arms_against_pinocchio(name):
    """M, gravity, C q' and the inverse dynamics of each URDF in `MORE_ARMS`, bare and
    with a payload at its tip, against Pinocchio's model of the same file."""
    try:
        path = robot_path(MORE_ARMS[name])
    except FileNotFoundError:
        pytest.skip(f"this example-robot-data does not ship {MORE_ARMS[name]}")
    full = pin.buildModelFromUrdf(path)
    # phadapt's default tip: the child link of the last movable joint.
    last = full.njoints - 1
    tip = next(f.name for f in full.frames if f.parentJoint == last and f.type == pin.BODY)
    payload = Payload(tip, mass=0.7, com=(0.01, -0.02, 0.04), inertia=np.eye(3) * 2e-3)
    model = load_robot(path, payload=payload, uncertain={"payload": (np.zeros(10), None)})
    assert model.chain.tip_link == tip
    bare, loaded = _pin_models(dict(path=MORE_ARMS[name], locked={}, payload=payload))
    system = model.system
    assert system.dof == bare.nv
    assert model.chain.joint_names == tuple(bare.names[1:])
    rng = np.random.default_rng(7)
    qs = rng.uniform(-np.pi, np.pi, (20, system.dof))
    vs, accs = rng.normal(size=(2, 20, system.dof))
    evaluate = _batched_dynamics(system)
    for theta, reference_model in ((system.nominal, bare), (system.real, loaded)):
        ours = jax.tree.map(np.asarray, evaluate(theta, *map(jnp.asarray, (qs, vs, accs))))
        reference = _pin_reference(reference_model, qs, vs, accs)
        for quantity in ours:
            error = _relative_error(ours[quantity], reference[quantity])
            assert error < TOL, (name, quantity, error)
