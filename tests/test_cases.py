"""Named cases (`phadapt.case`), the robot catalog and the ``--system`` command line."""

import importlib.metadata

import numpy as np
import pytest

import phadapt
from phadapt._robots import ROBOTS, robot_path, robot_spec
from phadapt._robots._urdf import load_urdf, parse_chain
from phadapt.cli import main
from phadapt.cli._systems import parse_uncertain


def test_default_case_is_the_paper():
    c = phadapt.case()
    assert c.name == "planar_2r" and c.torque_limits is None
    assert c.system.parameter_names == phadapt.planar_2r().parameter_names
    assert c.gains.diagonals() == phadapt.paper_gains().diagonals()


def test_builtin_cases_and_errors():
    chain = phadapt.case("chain:3")
    assert chain.system.dof == 3 and chain.gains.ka.shape == (6, 6)
    assert phadapt.case("pendulum").system.dof == 1
    with pytest.raises(ValueError, match="Unknown system 'nope'.*phadapt systems"):
        phadapt.case("nope")
    with pytest.raises(ValueError, match="chain:K"):
        phadapt.case("chain:x")
    with pytest.raises(ValueError, match="apply to robots"):
        phadapt.case("pendulum", payload_mass=1.0)


def test_parse_uncertain():
    assert parse_uncertain("payload, d1=0:0.5,panda_link7.izz") == {
        "payload": None,
        "d1": (0.0, 0.5),
        "panda_link7.izz": None,
    }
    with pytest.raises(ValueError, match="NAME=NOMINAL:REAL"):
        parse_uncertain("d1=0")


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_catalog_matches_its_urdf(name):
    """Joint names, limits and the flange exist in the URDF; torque limits equal the
    URDF's <limit effort> (Panda and UR5: also the published values)."""
    spec = robot_spec(name)
    urdf = load_urdf(robot_path(spec.urdf))
    chain = parse_chain(urdf, tip_link=spec.tip_link, locked_joints=spec.locked_joints)
    assert chain.joint_names == spec.joints and chain.tip_link == spec.tip_link
    effort = [urdf.joint_map[j].limit.effort for j in spec.joints]
    np.testing.assert_allclose(spec.torque_limits, effort)
    for field in ("home", "amplitude", "frequency", "kp", "kd"):
        assert len(getattr(spec, field)) == chain.dof
    low, high = chain.limits.T
    assert np.all(
        (np.add(spec.home, spec.amplitude) < high)
        & (np.subtract(spec.home, spec.amplitude) > low)
    )


def test_published_limits():
    assert robot_spec("panda").torque_limits == (87.0,) * 4 + (12.0,) * 3
    assert robot_spec("ur5").torque_limits == (150.0,) * 3 + (28.0,) * 3


def test_missing_extra_names_the_install_command(monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    with pytest.raises(ModuleNotFoundError, match=r'pip install "phadapt\[robots\]"'):
        phadapt.case("panda")


@pytest.mark.slow
def test_panda_case_with_first_joints_and_uncertain():
    uncertain = {"payload.m": None, "payload.mcz": None, "d1": (0.0, 0.5)}
    with pytest.raises(ValueError, match="`uncertain` must be a mapping"):
        phadapt.case("panda:2", uncertain="payload.m,payload.mcz,d1=0:0.5")
    c = phadapt.case("panda:2", payload_mass=2.0, uncertain=uncertain)
    assert c.system.dof == 2 and c.name == "panda:2"
    assert c.system.parameter_names == ("payload.m", "payload.mcz", "d1")
    np.testing.assert_allclose(c.system.nominal, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(c.system.real, [2.0, 2.0 * 0.06, 0.5])
    np.testing.assert_allclose(c.torque_limits, [87.0, 87.0])
    assert c.gains.kp.shape == (2, 2) and c.gains.ka.shape == (3, 3)
    phadapt.check_affine(c.system)


def test_systems_subcommand(capsys):
    assert main(["systems"]) == 0
    out = capsys.readouterr().out
    for name in ("planar_2r", "chain:K", "panda", "ur5", "kinova", "--urdf PATH"):
        assert name in out


@pytest.mark.slow
def test_system_flags_on_the_command_line(tmp_path, capsys):
    """--system reaches the Monte Carlo (a 2-link chain: the robot closed loop is the
    notebook's, which the suite also runs); robot flags fail with one clear line."""
    out = tmp_path / "mc"
    args = ["montecarlo", "--system", "chain:2", "--out", str(out), "--n", "2"]
    args += ["--t1", "0.2", "--num-save", "5", "--compare-n", "0", "--no-progress"]
    assert main(args) == 0
    assert (out / "summary.json").exists()
    assert main(["montecarlo", "--system", "nope", "--out", str(out)]) == 2
    assert "Unknown system" in capsys.readouterr().err
    bad = ["compare", "--system", "panda", "--uncertain", "d1=0", "--out", str(out)]
    assert main(bad) == 2
    assert "NAME=NOMINAL:REAL" in capsys.readouterr().err
