"""Identifiability from the regressor: rank, null space, base parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit

import phadapt
from phadapt._robots._parameters import transform_matrix
from phadapt.robots import (
    Payload,
    identifiability,
    identifiable_parameters,
    load_robot,
    parameter_names,
)


def _sine_samples(k, n=80):
    t = np.linspace(0.0, 2 * np.pi, n)[:, None] * np.ones((1, k))
    return np.sin(t), np.cos(t), -np.sin(t)


def test_planar_2r_all_identifiable_torque_regressor(paper):
    system = paper[0]
    result = identifiable_parameters(system, *_sine_samples(2))
    assert result.rank == 4
    assert result.independent == ("m1", "m2", "d1", "d2")
    assert result.dependent == {} and result.null_space.shape == (4, 0)
    np.testing.assert_allclose(result.base_parameters(system.real), system.real)


def test_planar_2r_all_identifiable_eq31_regressor(paper):
    """The paper's regressor (31) along q = qd = sin t: all four parameters excite."""
    system, gains, trajectory = paper
    ts = jnp.linspace(0.0, 2 * np.pi, 80)
    q, y, _ = jax.vmap(trajectory.derivatives)(ts)
    delta = check_jit(
        jax.vmap(lambda t, q, y: phadapt.regressor(system, trajectory, gains, t, q, y))
    )(ts, q, y)
    for method in ("ordered", "pivoted"):
        result = identifiability(delta, system.parameter_names, method=method)
        assert result.rank == 4 and set(result.independent) == set(system.parameter_names)


def test_constant_configuration_is_not_exciting(paper):
    """At rest (q' = q'' = 0, no gravity) nothing is identifiable; a column of zeros is
    reported as a dependent with no combination, and spans the null space."""
    system = paper[0]
    zeros = np.zeros((10, 2))
    result = identifiable_parameters(system, zeros + 0.3, zeros, zeros)
    assert result.rank == 0 and result.independent == ()
    assert result.dependent == {n: {} for n in system.parameter_names}
    assert result.null_space.shape == (4, 4)


@pytest.mark.slow
def test_panda_flange_payload_is_collinear_with_link7(panda_path):
    """A payload on the flange moves with body 7: its 10 columns are link 7's columns
    times the constant map T(link7 <- payload frame), so 20 columns have rank <= 10."""
    payload = Payload("panda_link8", mass=0.5, com=(0.0, 0.02, 0.05))
    model = load_robot(
        panda_path,
        locked_joints={"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
        payload=payload,
        uncertain={"panda_link7": (None, None), "payload": (np.zeros(10), None)},
    )
    system = model.system
    rng = np.random.default_rng(7)
    q, qdot, qddot = rng.uniform(-2.0, 2.0, (3, 60, 7))
    result = identifiable_parameters(system, q, qdot, qddot)
    link7, load = parameter_names("panda_link7"), parameter_names("payload")
    assert result.rank <= 10
    assert set(result.independent) <= set(link7)
    assert set(load) <= set(result.dependent)
    assert result.null_space.shape[1] == 20 - result.rank
    # The exact relation: Y_payload = Y_link7 A, A the frame change payload -> link 7.
    frame_map = transform_matrix(model.chain.frames["panda_link8"][1] @ payload.pose())
    exact = np.concatenate([frame_map, -np.eye(10)])  # Y [A; -I] = 0
    residual = np.linalg.norm(result.null_space @ (result.null_space.T @ exact) - exact)
    assert residual < 1e-8
    if result.rank == 10:  # each payload parameter is the combination A says
        for j, name in enumerate(load):
            got = np.array([result.dependent[name].get(n, 0.0) for n in link7])
            np.testing.assert_allclose(got, frame_map[:, j], atol=1e-8)
    groups = result.groups()
    assert groups[0].startswith("panda_link7.m ") and "payload.m" in groups[0]


def test_bad_shapes(paper):
    system = paper[0]
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        identifiable_parameters(system, np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="3 columns for 4"):
        identifiability(np.zeros((5, 2, 3)), system.parameter_names)
    with pytest.raises(ValueError, match="`method`"):
        identifiability(np.zeros((5, 2, 4)), system.parameter_names, method="svd")


@pytest.fixture(scope="module")
def panda_path():
    pytest.importorskip("pinocchio", reason="example-robot-data comes with the robot tests")
    from helpers import robot_path

    return robot_path("panda_description/urdf/panda.urdf")
