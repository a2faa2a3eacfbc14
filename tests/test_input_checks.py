"""Inputs that used to give silent wrong results or misleading messages: a sampled member
that runs away, options a sampled run ignores, finite-difference checks that refused a
valid robot, messages that contradicted themselves, sizes found too late, and float32."""

import argparse
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phadapt
from phadapt._sim import Deployment
from phadapt.cli import main
from phadapt.cli._args import disturbance_spec


def _mass_1dof():
    return phadapt.MechanicalSystem(
        mass_matrix=lambda q, th: jnp.reshape(th["m"], (1, 1)) + 0 * q[0],
        dof=1,
        uncertain={"m": (1.0, 1.0)},
    )


def _pd_law(system, kp, kd):
    gains = phadapt.Gains(kp=[kp], kd=[kd], ka=[1.0])
    return phadapt.PDPlusFeedforward(system, lambda t: jnp.zeros(1) * t, gains)


def _no_run_folder(tmp_path, name="out"):
    return not (tmp_path / name).exists() and not (tmp_path / f"{name}.partial").exists()


# -- a sampled member that runs away (cause 5) -------------------------------------------


def test_a_sampled_loop_that_runs_away_is_diverged_not_successful():
    """A PD law far too stiff for 1 Hz: |q| grows ~100x per sample, still finite after
    10 samples. It is DIVERGED (and `simulate` raises with the advice); the same law at
    1 kHz stays SUCCESS."""
    system = _mass_1dof()
    law = _pd_law(system, 1000.0, 100.0)
    kwargs = dict(q0=[0.3], t1=10.0, num_save=11)
    sol = phadapt.simulate(system, law, deployment=Deployment(1.0), throw=False, **kwargs)
    assert np.all(np.isfinite(sol.q)) and np.max(np.abs(sol.q)) > 1e20
    assert int(sol.status) == phadapt.Status.DIVERGED
    with pytest.raises(RuntimeError, match="DIVERGED.*raise the sample rate"):
        phadapt.simulate(system, law, deployment=Deployment(1.0), **kwargs)
    stable = phadapt.simulate(system, law, deployment=Deployment(1000.0), **kwargs)
    assert int(stable.status) == phadapt.Status.SUCCESS


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no overflow in a cast
def test_montecarlo_leaves_diverged_members_out_of_the_statistics(tmp_path, capsys):
    """The issue's ``--sample-rate 1`` run: members that reach 1e45 were SUCCESS."""
    out = tmp_path / "mc"
    argv = ["montecarlo", "--sample-rate", "1", "--n", "4", "--chunk", "4", "--t1", "4"]
    argv += ["--num-save", "5", "--compare-n", "0", "--no-progress", "--out", str(out)]
    main(argv)
    summary = json.loads((out / "summary.json").read_text())
    results = np.load(out / "results.npz")
    diverged = results["status"] == phadapt.Status.DIVERGED
    assert summary["failures_by_status"]["DIVERGED"] == int(diverged.sum()) > 0
    assert summary["n_failed"] == summary["n"]  # none left as a success
    finite = np.isfinite(results["qbar_max"][diverged])
    assert np.all(results["qbar_max"][diverged][finite] > 1e12)


# -- options that cannot mean what they say (cause 6) ------------------------------------


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--sample-rate", "100", "--fixed-step", "0.01"], "takes no --fixed-step"),
        (["--sample-rate", "100", "--rtol", "1e-3"], "takes no --rtol"),
        (["--nominal", "--adaptation", "sigma:0.5"], "--adaptation sigma"),
        (["--sample-rate", "100", "--delay-samples", "500"], "not shorter than the horizon"),
    ],
)
def test_montecarlo_refuses_options_it_would_ignore(tmp_path, capsys, extra, message):
    argv = ["montecarlo", "--n", "4", "--t1", "1", "--num-save", "3", "--compare-n", "0"]
    argv += ["--no-progress", "--out", str(tmp_path / "out"), *extra]
    assert main(argv) == 2  # a refusal of the input
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert _no_run_folder(tmp_path)


def test_tune_refuses_an_idle_delay_before_its_folder(tmp_path, capsys):
    argv = ["tune", "--steps", "1", "--batch", "1", "--heldout", "1", "--t1", "1"]
    argv += ["--sample-rate", "100", "--delay-samples", "500", "--baseline", "none"]
    argv += ["--no-progress", "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "not shorter than the horizon" in err and len(err.strip().splitlines()) == 1
    assert _no_run_folder(tmp_path)


def test_a_delay_as_long_as_the_horizon_is_refused_by_the_api():
    system = _mass_1dof()
    law = _pd_law(system, 20.0, 6.0)
    deployment = Deployment(100.0, delay_samples=500)
    with pytest.raises(ValueError, match=r"`delay_samples` \(500\).*100 samples"):
        phadapt.simulate(system, law, q0=[0.3], t1=1.0, num_save=11, deployment=deployment)
    with pytest.raises(ValueError, match="delay_samples"):
        deployment.on_grid(np.linspace(0.0, 1.0, 11))
    assert deployment.on_grid(np.linspace(0.0, 5.01, 502)).samples_per_save == 1


# -- the finite-difference checks (cause 13) ----------------------------------------------


_PENDULUM_Y = """<robot name="pendulum_y">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.31 0.17 0.23" rpy="0.1 0.2 0.3"/><mass value="1.3"/>
      <inertia ixx="0.011" iyy="0.017" izz="0.013" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0" rpy="0.3 0.1 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
</robot>
"""


def _urdf(tmp_path, text, name="robot.urdf"):
    pytest.importorskip("yourdfpy", reason="URDFs need the [robots] extra")
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_constant_mass_matrix_passes_the_derivative_checks(tmp_path):
    """A 1-DoF pendulum about a tilted y axis, centre of mass off the axis: M is constant,
    so d/dq (x^T M y) is 0 and its central differences are pure rounding (once refused:
    "`mass_form_gradient(q, x, y, params)` must equal d/dq (x^T M(q) y)")."""
    from phadapt.robots import from_urdf

    system = from_urdf(_urdf(tmp_path, _PENDULUM_Y))
    masses = [
        system.mass_matrix(jnp.array([q]), system.params(system.real)) for q in (0.0, 2.0)
    ]
    np.testing.assert_allclose(masses[0], masses[1], rtol=1e-12)


def test_the_derivative_checks_still_refuse_a_wrong_formula():
    """The rounding allowance does not let an O(1) error through."""
    from phadapt._systems import RobotDynamics

    def mass(q, th):
        return jnp.reshape(th["m"] * (2.0 + jnp.cos(q[0])), (1, 1))

    def wrong_gradient(q, x, y, params):
        return -x * y * params["m"] * jnp.sin(q) * 1.01

    with pytest.raises(ValueError, match="mass_form_gradient"):
        phadapt.MechanicalSystem(
            mass_matrix=mass,
            fast_paths=RobotDynamics(mass_form_gradient=wrong_gradient),
            dof=1,
            uncertain={"m": (1.0, 1.0)},
        )


def test_a_refused_robot_is_named_by_its_urdf(tmp_path):
    from phadapt.robots import from_urdf

    path = _urdf(tmp_path, _PENDULUM_Y, "pendulum.urdf")
    with pytest.raises(ValueError, match=f"The robot of {path} is refused: `mass_matrix`"):
        from_urdf(path, uncertain={"l1": ([0.0] * 10, [0.0] * 10)})  # no body: M = 0


def test_uncertain_values_that_no_robot_has_are_refused(tmp_path):
    """``--uncertain l1.m=-1:1`` ran: M stayed positive definite with a negative nominal
    mass. Either end of an uncertain value must be a rigid body (and friction >= 0)."""
    from phadapt.robots import from_urdf

    path = _urdf(tmp_path, _PENDULUM_Y)
    for uncertain, message in (
        (
            {"l1.m": (-1.0, 1.0)},
            re.escape(f"The robot of {path} is refused: the nominal values of body 'l1'")
            + " are not a rigid body's: its mass must be >= 0, got -1",
        ),
        ({"l1.m": (1.3, -2.0)}, "real values of body 'l1' are not a rigid body's: its mass"),
        ({"l1.ixx": (None, 50.0)}, "real values of body 'l1'.*triangle inequality"),
        ({"d1": (0.1, -0.5)}, r"real value of `uncertain\['d1'\]` is a friction coefficient"),
    ):
        with pytest.raises(ValueError, match=message):
            from_urdf(path, uncertain=uncertain)
    from_urdf(path, uncertain={"l1.m": (1.0, 1.6), "d1": (0.0, 0.2)})  # a heavier link


# -- messages that contradicted themselves (cause 15) ------------------------------------


def test_a_numerically_singular_mass_matrix_is_not_called_indefinite():
    with pytest.raises(ValueError, match="numerically singular.*0.01.*1e\\+300") as err:
        phadapt.MechanicalSystem(
            mass_matrix=lambda q, th: jnp.diag(jnp.array([th["m"], 0.01])) + 0 * q[0],
            dof=2,
            uncertain={"m": (1e300, 1e300)},
        )
    assert "not positive definite" not in str(err.value)


def test_a_robot_value_out_of_range_is_named(tmp_path):
    """``payload.m=0:1e300`` blamed `mass_action`; now the value itself is named."""
    from phadapt.robots import Payload, from_urdf

    path = _urdf(tmp_path, _PENDULUM_Y)
    payload = Payload("l1", 0.5)
    with pytest.raises(ValueError, match=r"real value of `uncertain\['payload.m'\]`.*1e\+300"):
        from_urdf(path, payload=payload, uncertain={"payload.m": (0.0, 1e300)})
    with pytest.raises(ValueError, match=r"`payload.m` must be finite and at most"):
        from_urdf(path, payload=Payload("l1", 1e300))


def test_deployment_takes_numpy_integers_and_refuses_bools():
    deployment = Deployment(10.0, delay_samples=np.int64(1), substeps=np.int32(2))
    assert type(deployment.delay_samples) is int and deployment.delay_samples == 1
    assert type(deployment.substeps) is int and deployment.substeps == 2
    for bad in (True, 1.0, -1):
        with pytest.raises(ValueError, match="delay_samples"):
            Deployment(10.0, delay_samples=bad)


def test_the_seed_is_refused_in_range_terms(capsys, tmp_path):
    """The API takes a `key` (no `seed`); the command line's seed names its range."""
    with pytest.raises(SystemExit) as exit_:
        main(["montecarlo", "--seed", str(2**70), "--out", str(tmp_path / "o")])
    assert exit_.value.code == 2
    assert "must lie in [-2**63, 2**63)" in capsys.readouterr().err


# -- sizes checked before any folder (cause 17) ------------------------------------------


def _chain_urdf(links: int) -> str:
    inertial = (
        '<inertial><origin xyz="0.05 0 0"/><mass value="0.1"/><inertia ixx="0.001" '
        'iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    parts = ['<robot name="chain"><link name="base"/>']
    for i in range(1, links + 1):
        parent = "base" if i == 1 else f"l{i - 1}"
        parts.append(f'<link name="l{i}">{inertial}</link>')
        parts.append(
            f'<joint name="j{i}" type="revolute"><parent link="{parent}"/>'
            f'<child link="l{i}"/><origin xyz="0.1 0 0"/><axis xyz="0 0 1"/>'
            '<limit lower="-3" upper="3" effort="10" velocity="5"/></joint>'
        )
    return "".join(parts) + "</robot>"


def test_a_robot_with_too_many_joints_is_refused_before_compiling(tmp_path, capsys):
    from phadapt._robots._build import MAX_DOF
    from phadapt.robots import from_urdf

    path = _urdf(tmp_path, _chain_urdf(200), "chain200.urdf")
    with pytest.raises(ValueError, match=f"200 moving joints; at most {MAX_DOF}"):
        from_urdf(path)
    assert main(["montecarlo", "--urdf", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "200 moving joints" in capsys.readouterr().err
    assert _no_run_folder(tmp_path)


@pytest.mark.parametrize(
    "argv",
    [
        ["tune", "--heldout", "1000000000"],
        ["tune", "--batch", "1000000000"],
        ["montecarlo", "--sample-rate", "1e9", "--num-save", "2", "--compare-n", "0"],
        ["compare", "--sample-rate", "1e9", "--num-save", "2"],
    ],
)
def test_sizes_beyond_memory_are_refused_before_any_folder(tmp_path, capsys, argv):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "GB" in err and "this machine has" in err
    assert _no_run_folder(tmp_path)


def test_member_memory_estimate_passes_ordinary_batches():
    from phadapt._tuning import check_member_memory

    system = _mass_1dof()
    check_member_memory(system, 64, 256, num_save=401)
    with pytest.raises(ValueError, match="--batch or --heldout"):
        check_member_memory(system, 10**12, 0)


# -- float32, and the disturbance's sign (cause 18) --------------------------------------


def test_float32_is_said_once_and_recorded(capsys):
    from phadapt import _config

    assert _config.command_precision() == "float64"
    _config._said_float32.clear()
    jax.config.update("jax_enable_x64", False)
    try:  # no computation in between: nothing is compiled in float32
        assert _config.command_precision() == "float32"
        assert _config.command_precision() == "float32"
    finally:
        jax.config.update("jax_enable_x64", True)
        _config._said_float32.clear()
    err = capsys.readouterr().err
    assert err.count("float64 is off") == 1


def test_the_report_prints_no_certificate_in_float32(capsys):
    from phadapt.cli._montecarlo import _report

    pct = {"ise": {"p50": 0.1}}
    summary = dict(
        controller_law="adaptive",
        n=4,
        n_failed=0,
        n_not_settled=0,
        l2_bound_violations=0,
        certificate_holds=True,
        percentiles=pct,
        wall_time_s=1.0,
        trajectories_per_second=4.0,
        devices=1,
        backend="cpu",
    )
    _report(summary | {"precision": "float64"}, "out")
    assert "L2-bound violations=0" in capsys.readouterr().out
    _report(summary | {"precision": "float32"}, "out")
    printed = capsys.readouterr().out
    assert "L2-bound violations" not in printed and "float32" in printed


@pytest.mark.slow
def test_the_command_line_in_float32_warns_and_records_it(tmp_path):
    out = tmp_path / "f32"
    argv = ["montecarlo", "--n", "4", "--chunk", "4", "--t1", "2", "--num-save", "3"]
    argv += ["--compare-n", "0", "--no-progress", "--out", str(out)]
    env = os.environ | {"PHADAPT_ENABLE_X64": "0"}
    done = subprocess.run(
        [sys.executable, "-m", "phadapt", *argv], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr.count("float64 is off") == 1
    assert "L2-bound violations" not in done.stdout
    assert json.loads((out / "summary.json").read_text())["precision"] == "float32"


def test_a_negative_constant_disturbance_is_accepted_as_the_api_does():
    assert disturbance_spec("constant:-1") == ("constant", [-1.0])
    assert disturbance_spec("sine:-2:3") == ("sine", [-2.0, 3.0])
    phadapt.Disturbance("constant", -1.0)  # what the command line builds from it
    for bad in ("noise:-1:2", "sine:1:-3", "constant:inf", "constant:nan"):
        with pytest.raises(argparse.ArgumentTypeError):
            disturbance_spec(bad)
