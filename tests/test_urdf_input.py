"""URDF input: a file parses strictly or is refused with one line naming the file and what
is wrong (damaged XML, entities, missing names and links); the robot's physics is checked
(duplicate names, rigid-body inertias, masses, joint limits); chains with no movable joint
or several branches say what to choose; the command line prints such a refusal as one
line with exit status 2."""

import re

import numpy as np
import pytest

pytest.importorskip("yourdfpy", reason="reading a URDF needs yourdfpy")

from phadapt._robots._kinematics import frame_pose  # noqa: E402
from phadapt._robots._urdf import load_urdf, parse_chain  # noqa: E402
from phadapt.cli import main  # noqa: E402
from phadapt.robots import Payload, robot_path  # noqa: E402

INERTIA = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>'


def link(name, mass="1.0", inertia=INERTIA):
    return (
        f'  <link name="{name}">\n    <inertial>\n      <origin xyz="0 0 0.05"/>\n'
        f'      <mass value="{mass}"/>\n      {inertia}\n    </inertial>\n  </link>\n'
    )


def joint(name, parent, child, kind="revolute", limit='lower="-2" upper="2"'):
    return (
        f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n'
        f'    <child link="{child}"/>\n    <origin xyz="0 0 0.1"/>\n    <axis xyz="0 0 1"/>\n'
        f'    <limit {limit} effort="10" velocity="2"/>\n  </joint>\n'
    )


def chain(n, links=None, joints=None):
    """An n-joint serial chain ``l0 .. ln``; `links` / `joints` replace entries by index."""
    links, joints = dict(links or {}), dict(joints or {})
    body = [links.get(i, link(f"l{i}")) for i in range(n + 1)]
    body += [joints.get(i, joint(f"j{i + 1}", f"l{i}", f"l{i + 1}")) for i in range(n)]
    return '<?xml version="1.0"?>\n<robot name="chain">\n' + "".join(body) + "</robot>\n"


def write(tmp_path, text, name="robot.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


def refused(path, *patterns):
    """The one-line `ValueError` of reading `path`, naming the file and each pattern."""
    with pytest.raises(ValueError) as info:
        parse_chain(load_urdf(path))
    message = str(info.value)
    assert "\n" not in message, message
    assert str(path) in message, message
    for pattern in patterns:
        assert re.search(pattern, message), message
    return message


def test_a_sound_chain_and_the_panda_still_load(tmp_path):
    assert parse_chain(load_urdf(write(tmp_path, chain(40)))).dof == 40
    panda = load_urdf(robot_path("panda_description/urdf/panda.urdf"))
    locked = {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.035}
    assert parse_chain(panda, locked_joints=locked).dof == 7


# -- 1. damaged files are refused, not recovered -------------------------------------------


def test_a_truncated_file_is_refused_not_loaded_as_a_shorter_chain(tmp_path):
    text = chain(40)
    lines = text.splitlines(keepends=True)
    cut = "".join(lines[: len(lines) // 2])  # ends between elements, mid-file
    refused(write(tmp_path, cut), r"line \d+", "(?i)premature end|not closed|end of data")


def test_a_file_cut_inside_an_attribute_is_refused(tmp_path):
    text = chain(40)
    cut = text[: text.index('name="l3"') + len('name="l')]
    refused(write(tmp_path, cut), r"line \d+")


def test_an_undefined_entity_is_refused(tmp_path):
    text = chain(3).replace('<link name="l2">', '<link name="l2&oops;">')
    refused(write(tmp_path, text), "oops", r"line \d+")


def test_entities_are_never_expanded(tmp_path):
    laughs = "".join(f'<!ENTITY l{i} "{f"&l{i - 1};" * 10 if i else "ha"}">' for i in range(10))
    bomb = f'<?xml version="1.0"?><!DOCTYPE robot [{laughs}]><robot name="&l9;"/>'
    refused(write(tmp_path, bomb, "bomb.urdf"), "(?i)entit")
    secret = tmp_path / "secret.txt"
    secret.write_text("s3cr3t")
    external = (
        f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file://{secret}">]>'
        '<robot name="r"><link name="&x;"/></robot>'
    )
    message = refused(write(tmp_path, external, "xxe.urdf"), "(?i)entit")
    assert "s3cr3t" not in message


# -- 2. malformed URDFs are one ValueError each ------------------------------------------


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("", "(?i)empty"),
        ("this is not xml at all", r"line \d+"),
        ("<foo/>", "<robot>"),
        ('<robot name="r"><link/></robot>', r"line 1.*<link>.*name"),
        ('<robot name="r"><link name="a"/><joint type="fixed"/></robot>', "<joint>.*name"),
    ],
    ids=["empty", "not-xml", "not-a-robot", "link-without-name", "joint-without-name"],
)
def test_malformed_files_are_one_line_errors(tmp_path, text, pattern):
    refused(write(tmp_path, text), pattern)


def test_a_joint_to_a_missing_link_is_named(tmp_path):
    text = chain(2, joints={1: joint("j2", "l1", "ghost")}).replace(link("l2"), "")
    refused(write(tmp_path, text), "j2", "'ghost'", r"line \d+")


def test_a_missing_file_is_refused(tmp_path):
    refused(tmp_path / "absent.urdf", "(?i)not a file|no such file")


@pytest.mark.parametrize("text", ["", "<foo/>", chain(40)[:900]], ids=["empty", "foo", "cut"])
def test_the_command_line_prints_one_line_and_exits_2(tmp_path, capsys, text):
    path = write(tmp_path, text)
    args = ["montecarlo", "--urdf", str(path), "--out", str(tmp_path / "mc"), "--n", "1"]
    assert main([*args, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("phadapt: error: "), err
    assert str(path) in err[0]
    assert not (tmp_path / "mc").exists()


# -- 3. robot physics ---------------------------------------------------------------------


def test_duplicate_link_and_joint_names_are_refused(tmp_path):
    text = chain(2).replace("</robot>", link("l1") + "</robot>")
    refused(write(tmp_path, text, "links.urdf"), "(?i)duplicate|twice|more than once", "'l1'")
    text = chain(3, joints={2: joint("j1", "l2", "l3")})
    refused(write(tmp_path, text, "joints.urdf"), "(?i)duplicate|twice|more than once", "'j1'")


@pytest.mark.parametrize(
    "inertia, pattern",
    [
        ('<inertia ixx="nan" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>', "(?i)finite"),
        ('<inertia ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>', "ixx"),
        ("", "(?i)no <inertia>"),
    ],
    ids=["nan", "missing-entry", "missing"],
)
def test_link_inertias_are_complete_and_finite(tmp_path, inertia, pattern):
    text = chain(2, links={1: link("l1", inertia=inertia)})
    refused(write(tmp_path, text), "'l1'", pattern, r"line \d+")


@pytest.mark.parametrize(
    "diagonal, pattern",
    [("-0.01 0.01 0.01", "positive semidefinite"), ("0.01 0.01 0.05", "triangle inequality")],
    ids=["negative", "triangle"],
)
def test_moving_link_inertias_must_be_a_rigid_bodys(tmp_path, diagonal, pattern):
    # the mass matrices of these chains stay positive definite: only this check catches them
    ixx, iyy, izz = diagonal.split()
    inertia = f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>'
    path = write(tmp_path, chain(2, links={1: link("l1", inertia=inertia)}))
    with pytest.raises(ValueError, match=f"The inertia of link 'l1' must .*{pattern}"):
        parse_chain(load_urdf(path))
    # on the fixed base it moves nothing: the file loads (real URDFs have such links)
    assert parse_chain(load_urdf(path), locked_joints={"j1": 0.0}).dof == 1


def test_payload_and_links_share_the_rigid_body_check():
    with pytest.raises(ValueError, match="(?i)triangle"):
        Payload("tip", mass=1.0, inertia=np.diag([0.01, 0.01, 0.05]))
    Payload("tip", mass=1.0, inertia=np.diag([0.01, 0.01, 0.02]))  # a flat disc: accepted


@pytest.mark.parametrize(
    "mass, pattern",
    [("-1", ">= 0"), ("nan", "(?i)finite"), ("1e300", "1e\\+?12"), ("", "(?i)mass")],
    ids=["negative", "nan", "absurd", "empty"],
)
def test_link_masses_are_finite_non_negative_and_plausible(tmp_path, mass, pattern):
    text = chain(2, links={1: link("l1", mass=mass)})
    refused(write(tmp_path, text), "'l1'", pattern)


def test_an_inertial_without_mass_is_refused(tmp_path):
    text = chain(2).replace('<mass value="1.0"/>', "", 1)
    refused(write(tmp_path, text), "'l0'", "(?i)no <mass>")


def test_absurd_inertias_are_refused(tmp_path):
    big = '<inertia ixx="1e300" ixy="0" ixz="0" iyy="1e300" iyz="0" izz="1e300"/>'
    refused(write(tmp_path, chain(2, links={2: link("l2", inertia=big)})), "'l2'", "1e\\+?12")


@pytest.mark.parametrize(
    "limit, pattern",
    [('lower="2" upper="-2"', "(?i)lower.*upper"), ('lower="nan" upper="2"', "(?i)finite")],
    ids=["inverted", "nan"],
)
def test_joint_limits_are_ordered_numbers(tmp_path, limit, pattern):
    text = chain(2, joints={1: joint("j2", "l1", "l2", limit=limit)})
    refused(write(tmp_path, text), "'j2'", pattern)


def test_frame_pose_checks_the_length_of_q(tmp_path):
    robot = parse_chain(load_urdf(write(tmp_path, chain(3))))
    np.testing.assert_allclose(
        np.asarray(frame_pose(robot, np.zeros(3), "l3"))[:3, 3], [0, 0, 0.3], atol=1e-12
    )
    for q in (np.zeros(2), np.zeros(4), np.zeros((3, 1))):
        with pytest.raises(ValueError, match=r"`q` must have shape \(3,\)"):
            frame_pose(robot, q, "l3")


@pytest.mark.parametrize(
    "text, options",
    [
        (
            chain(
                2, joints={i: joint(f"j{i + 1}", f"l{i}", f"l{i + 1}", "fixed") for i in (0, 1)}
            ),
            {},
        ),
        ('<robot name="one">' + link("l0") + "</robot>", {}),
        (chain(2), dict(locked_joints={"j1": 0.0, "j2": 0.1})),
        (chain(2), dict(tip_link="l0")),
    ],
    ids=["all-fixed", "single-link", "all-locked", "tip-is-base"],
)
def test_a_chain_without_movable_joints_says_so(tmp_path, text, options):
    with pytest.raises(ValueError, match="no movable joint between") as info:
        parse_chain(load_urdf(write(tmp_path, text)), **options)
    assert "'l0'" in str(info.value)


# -- 4. trees -------------------------------------------------------------------------------


def test_a_tree_without_tip_link_asks_for_tip_link_first(tmp_path):
    # l0 - j1 - l1, then two fingers l1 - j2 - l2 and l1 - j3 - l3
    text = chain(2).replace("</robot>", link("l3") + joint("j3", "l1", "l3") + "</robot>")
    with pytest.raises(ValueError, match="choose `tip_link`") as info:
        parse_chain(load_urdf(write(tmp_path, text)))
    message = str(info.value)
    assert message.startswith("Not a serial chain: the movable joints ['j2', 'j3']"), message
    assert "['l2', 'l3']" in message, message
    assert "'j3': 0.0" in message and "'j1'" not in message.split("locked_joints")[1], message
    chosen = parse_chain(
        load_urdf(tmp_path / "robot.urdf"), tip_link="l2", locked_joints={"j3": 0}
    )
    assert chosen.joint_names == ("j1", "j2")
