"""The built-in planar chain on the robots' recursions: every model term against the generic
autodiff model of the same chain (M from the link Jacobians, derivatives by autodiff) and
against Pinocchio models of it, at random configurations, velocities and parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_jit

import phadapt

TOLERANCE = 1e-12


def _random_chain(k, seed, recursive):
    """A k-link chain with random lengths, centres, inertias and gravity; masses, dampers
    and the last inertia uncertain (random nominal and real values)."""
    rng = np.random.default_rng(seed)
    constants = {f"l{i}": rng.uniform(0.3, 1.5) for i in range(1, k)}
    constants |= {f"r{i}": rng.uniform(0.1, 1.0) for i in range(1, k + 1)}
    constants |= {f"I{i}": rng.uniform(0.05, 0.5) for i in range(1, k)}
    uncertain = {f"m{i}": tuple(rng.uniform(0.5, 2.0, 2)) for i in range(1, k + 1)}
    uncertain |= {f"d{i}": tuple(rng.uniform(0.0, 1.0, 2)) for i in range(1, k + 1)}
    uncertain[f"I{k}"] = tuple(rng.uniform(0.05, 0.5, 2))
    return phadapt.planar_chain(
        k, uncertain, constants, gravity=rng.uniform(1.0, 10.0), recursive=recursive
    )


def _terms(system, trajectory, gains):
    """M, rho, C(q, q') q', D, the input (30) and the regressor (31) at a batch of points."""

    def one(theta, q, v, t):
        return {
            "M": system.mass(q, theta),
            "rho": system.rho(q, theta),
            "C": phadapt.coriolis(system, theta, q, v, v),
            "D": system.damping_matrix(q, v, theta),
            "dH/dq": system.hamiltonian_gradient_q(q, v, theta),
            "u": phadapt.tracking_input(system, theta, trajectory, gains, t, q, v),
            "regressor": phadapt.regressor(system, trajectory, gains, t, q, v),
        }

    return check_jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def _assert_close(ours, reference, label):
    scale = max(float(np.max(np.abs(reference))), 1.0)
    error = float(np.max(np.abs(np.asarray(ours) - np.asarray(reference))))
    assert error <= TOLERANCE * scale, f"{label}: {error:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6])
def test_recursive_chain_matches_the_autodiff_model(k):
    new, old = _random_chain(k, k, True), _random_chain(k, k, False)
    assert new.fast_paths.mass_action is not None and old.fast_paths.mass_action is None
    assert new.parameter_names == old.parameter_names
    rng = np.random.default_rng(100 + k)
    trajectory = phadapt.Sinusoid(rng.uniform(0.2, 1.0, k), rng.uniform(0.5, 2.0, k))
    gains = phadapt.Gains.diagonal([20.0] * k, [10.0] * k, [1.0] * new.num_parameters)
    qs = jnp.asarray(rng.uniform(-np.pi, np.pi, (4, k)))
    vs, ts = jnp.asarray(rng.normal(size=(4, k))), jnp.asarray(rng.uniform(0, 40, 4))
    for theta in (new.nominal, new.real):
        ours = _terms(new, trajectory, gains)(theta, qs, vs, ts)
        reference = _terms(old, trajectory, gains)(theta, qs, vs, ts)
        for name, value in ours.items():
            _assert_close(value, reference[name], f"k={k} {name}")


@pytest.mark.parametrize("name", ["l1", "r2", "g"])
def test_geometry_declared_uncertain_takes_the_generic_path(name):
    """The recursions take no derivative in the lengths or ``g``, and the bodies are not
    affine in ``r_i``: such a chain keeps the autodiff model (A.4's check names them)."""
    constants = {"m2": 1.0, "d1": 0.0, "d2": 0.0}
    uncertain = {"m1": (1.2, 1.0), name: (1.0, 1.1)}
    system = phadapt.planar_chain(2, uncertain=uncertain, constants=constants)
    assert system.fast_paths.mass_action is None
    assert phadapt.planar_chain(3, recursive=True).fast_paths.inertia_covector is not None


def test_the_default_path_follows_the_number_of_links():
    from phadapt._robots._chains import RECURSIVE_FROM_LINKS

    for k in (1, RECURSIVE_FROM_LINKS - 1, RECURSIVE_FROM_LINKS, 16):
        recursive = phadapt.planar_chain(k).fast_paths.mass_action is not None
        assert recursive == (k >= RECURSIVE_FROM_LINKS)


def test_two_links_stay_eq41():
    """``planar_chain(2)`` is the paper's arm (41) and ``vertical_2r`` to rounding."""
    rng = np.random.default_rng(7)
    for chain, arm in (
        (phadapt.planar_chain(2), phadapt.planar_2r()),
        (phadapt.planar_chain(2, gravity=9.81), phadapt.vertical_2r()),
    ):
        for _ in range(5):
            q = jnp.asarray(rng.uniform(-np.pi, np.pi, 2))
            v = jnp.asarray(rng.normal(size=2))
            for theta in (arm.nominal, arm.real):
                for term in ("mass", "rho"):
                    ref = getattr(arm, term)(q, theta)
                    np.testing.assert_allclose(
                        getattr(chain, term)(q, theta), ref, rtol=TOLERANCE, atol=1e-14
                    )
                np.testing.assert_allclose(
                    chain.hamiltonian_gradient_q(q, v, theta),
                    arm.hamiltonian_gradient_q(q, v, theta),
                    rtol=TOLERANCE,
                    atol=1e-14,
                )


@pytest.mark.parametrize("k", [1, 4, 6])
def test_recursive_chain_matches_pinocchio(k):
    pin = pytest.importorskip("pinocchio", reason="compared against Pinocchio")
    from test_robots import _batched_dynamics, _pin_planar_chain, _pin_reference

    system = _random_chain(k, 20 + k, True)
    params = {n: float(v) for n, v in system.params(system.real).items()}
    model = _pin_planar_chain(k, params, params["g"])
    assert model.nq == k and isinstance(model, pin.Model)
    rng = np.random.default_rng(30 + k)
    qs, vs, accs = rng.normal(size=(3, 5, k))
    ours = _batched_dynamics(system)(system.real, *map(jnp.asarray, (qs, vs, accs)))
    reference = _pin_reference(model, qs, vs, accs)
    for quantity, value in ours.items():
        _assert_close(value, reference[quantity], f"k={k} {quantity}")


def _chain_urdf(k, params) -> str:
    """The same chain written as a URDF: continuous z joints, link i's inertial at
    ``r_i`` along x, joint i + 1 at ``l_i`` along x (``ixx = iyy = 0.5``: a rigid body's
    inertia, which turns about z alone never feel)."""
    links = ['<link name="base"/>']
    joints = []
    for i in range(1, k + 1):
        links.append(
            f'<link name="link{i}"><inertial><origin xyz="{params[f"r{i}"]!r} 0 0"/>'
            f'<mass value="{params[f"m{i}"]!r}"/><inertia ixx="0.5" ixy="0" ixz="0" '
            f'iyy="0.5" iyz="0" izz="{params[f"I{i}"]!r}"/></inertial></link>'
        )
        offset = params[f"l{i - 1}"] if i > 1 else 0.0
        parent = "base" if i == 1 else f"link{i - 1}"
        joints.append(
            f'<joint name="joint{i}" type="continuous"><parent link="{parent}"/>'
            f'<child link="link{i}"/><origin xyz="{offset!r} 0 0"/><axis xyz="0 0 1"/></joint>'
        )
    return f'<robot name="chain{k}">{"".join(links + joints)}</robot>'


def test_recursive_chain_matches_its_urdf_in_phadapt_and_pinocchio(tmp_path):
    """The chain's parameter map against the URDF builder and Pinocchio's parser of the
    same chain written as a file."""
    pin = pytest.importorskip("pinocchio", reason="compared against Pinocchio")
    from test_robots import _batched_dynamics, _pin_reference

    k = 4
    system = _random_chain(k, 40, True)
    params = {n: float(v) for n, v in system.params(system.real).items()}
    path = tmp_path / "chain.urdf"
    path.write_text(_chain_urdf(k, params))
    loaded = phadapt.robots.load_robot(path, gravity=(0.0, -params["g"], 0.0)).system
    model = pin.buildModelFromUrdf(str(path))
    model.gravity.linear = np.array([0.0, -params["g"], 0.0])
    rng = np.random.default_rng(41)
    qs, vs, accs = (jnp.asarray(a) for a in rng.normal(size=(3, 5, k)))
    ours = _batched_dynamics(system)(system.real, qs, vs, accs)
    urdf = _batched_dynamics(loaded)(loaded.real, qs, vs, accs)
    reference = _pin_reference(model, *(np.asarray(a) for a in (qs, vs, accs)))
    for quantity, value in ours.items():
        _assert_close(value, urdf[quantity], f"URDF {quantity}")
        _assert_close(value, reference[quantity], f"Pinocchio {quantity}")
