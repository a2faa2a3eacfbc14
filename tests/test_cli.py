"""The command line end to end: `phadapt reproduce`, the deployment options of a Monte
Carlo, the compilation cache, and bad arguments refused in one line."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import phadapt
from phadapt.cli import main


@pytest.mark.slow
def test_reproduce_writes_figures_and_summary(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--t1", "40"]) == 0
    for name in ("fig2.png", "fig3.png", "fig4.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    adaptive, nominal = summary["adaptive"], summary["nominal"]
    assert np.max(np.abs(adaptive["qbar_final"])) < 1e-3
    assert np.max(np.abs(nominal["qbar_final"])) > 1e-2
    for name, real in {"m1": 1.0, "m2": 1.0, "d1": 1.0, "d2": 1.0}.items():
        assert abs(adaptive["estimates_final"][name] - real) < 0.02
    assert adaptive["energy_balance_residual"] < 1e-8
    assert adaptive["ybar_l2_squared"] <= adaptive["l2_bound"]
    assert adaptive["lyapunov_final"] < 1e-3 * adaptive["lyapunov_initial"]
    assert "estimates_final" in capsys.readouterr().out


@pytest.mark.slow
def test_bad_arguments_give_one_line(tmp_path):
    for args in (["--kp", "-1", "2"], ["--q0", "nan", "0"], ["--t1", "zero"]):
        proc = subprocess.run(
            [sys.executable, "-m", "phadapt", "reproduce", "--out", str(tmp_path), *args],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode != 0
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and re.match(r"phadapt( \w+)?: error: ", lines[0]), proc.stderr


@pytest.mark.slow
def test_command_line_keeps_compiled_programs(tmp_path):
    """The persistent compilation cache: a run leaves its compiled programs in the cache
    folder, and a second run from them writes the same summary. (That the solves can be
    cached at all, holding no host callback, is test_compile's.)"""
    env = {**os.environ, "PHADAPT_CACHE_DIR": str(tmp_path / "cache")}
    summaries = []
    for run in ("first", "second"):
        out = tmp_path / run
        proc = subprocess.run(
            [sys.executable, "-m", "phadapt", "reproduce", "--out", str(out), "--t1", "2"],
            capture_output=True,
            text=True,
            timeout=600,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr
        summary = json.loads((out / "summary.json").read_text())
        summary.pop("run_id")  # each run has its own
        summaries.append(summary)
        assert any((tmp_path / "cache").iterdir())
    assert summaries[0] == summaries[1]


@pytest.mark.slow
def test_deployment_options_reach_the_files(tmp_path):
    import json

    import numpy as np

    args = ["montecarlo", "--out", str(tmp_path), "--n", "2", "--chunk", "2", "--t1", "0.5"]
    args += ["--num-save", "6", "--compare-n", "0", "--no-progress", "--sample-rate", "100"]
    args += ["--q-noise", "1e-3", "--encoder-counts", "4096", "--velocity", "filtered:0.02"]
    args += ["--torque-limit", "6", "--disturbance", "noise:0.1:5", "--delay-samples", "1"]
    args += ["--adaptation", "sigma:0.1", "--init-trajectory", "0.3"]
    assert main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["certificate_holds"] is False and summary["l2_bound_violations"] is None
    assert summary["deployment"]["sample_rate"] == 100.0
    assert summary["deployment"]["disturbance"]["kind"] == "noise"
    assert "saturation_fraction_max" in summary["percentiles"]
    npz = np.load(tmp_path / "results.npz")
    assert npz["saturation_fraction"].shape == (2, 2) and npz["estimate_error_max"].shape == (
        2,
    )
    # run.json says how the run was made: every argument, the defaults too
    manifest = json.loads((tmp_path / "run.json").read_text())
    assert manifest["phadapt_version"] == phadapt.__version__
    arguments = manifest["arguments"]
    assert arguments["velocity"] == ["filtered", 0.02] and arguments["torque_limit"] == [6.0]
    assert arguments["n"] == 2 and arguments["seed"] == 0 and arguments["rtol"] == 1e-6
    assert "handler" not in arguments


def test_bad_deployment_values_are_refused_in_one_line(capsys):
    for bad in (
        ["--velocity", "filtered:0"],
        ["--disturbance", "wind:3"],
        ["--adaptation", "sigma"],
        ["--torque-limit", "1", "2", "3"],
        ["--q-noise", "1e-3"],  # needs --sample-rate
        ["--sample-rate", "-5"],
    ):
        try:
            assert main(["compare", "--out", "unused", "--n", "1", *bad]) == 2
        except SystemExit as exit_:
            assert exit_.code != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert re.match(r"phadapt( \w+)?: error: ", err[-1]), err
