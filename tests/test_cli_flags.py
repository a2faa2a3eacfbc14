"""Command-line flags that reach the computation: each changes the files of a run in the
way its help says (against hand formulas or the Python API), and a bad value is refused
in one line.

The Monte Carlo runs are tiny (4 members, 1 s, 11 saves) and share one default run.
"""

import json
import re

import numpy as np
import pytest
from helpers import mass_2r

import phadapt
from phadapt.cli import build_parser, main

#: The small Monte Carlo every test here starts from (the paper's 2R case).
MC = ["--n", "4", "--chunk", "4", "--t1", "1", "--num-save", "11"]
MC += ["--compare-n", "0", "--no-progress"]
KP, KA = 20.0, np.array([3.0, 3.0, 10.0, 10.0])  # the paper's gains


def montecarlo(out, *extra):
    assert main(["montecarlo", "--out", str(out), *MC, *extra]) == 0
    return load(out)


def load(out):
    """``(results.npz as a dict, summary.json, run.json's arguments)``."""
    with np.load(out / "results.npz") as data:
        results = {k: data[k] for k in data.files}
    summary = json.loads((out / "summary.json").read_text())
    return results, summary, json.loads((out / "run.json").read_text())["arguments"]


@pytest.fixture
def refused(tmp_path, capsys):
    """``refused(command, *args, code=2)``: ``phadapt command --out DIR *args`` must end
    with exit status `code` and one ``phadapt...: error:`` line on stderr (no traceback,
    no usage dump), having written nothing. Returns that line."""

    def run(command, *args, code=2):
        out = tmp_path / "out"
        try:
            status = main([command, "--out", str(out), *args])
        except SystemExit as exit_:
            status = exit_.code
        err = capsys.readouterr().err.strip().splitlines()
        assert status == code, (status, err)
        assert len(err) == 1 and re.match(r"phadapt( \w+)?: error: ", err[0]), err
        assert list(tmp_path.iterdir()) == []
        return err[0]

    return run


def lyapunov_initial_by_hand(q0, p0, theta, nominal=(1.2, 1.2, 0.0, 0.0), kp=KP, ka=KA):
    """H(0) of eq. (36) for the paper's 2R arm and trajectory (qd(0) = 0, qd'(0) = 1):
    1/2 pbar^T M^-1 pbar + 1/2 qbar^T Kp qbar + 1/2 zbar^T Ka^-1 zbar, zhat(0) = 0."""
    q0, p0, theta = (np.asarray(x, float) for x in (q0, p0, theta))
    mass = mass_2r(q0, theta[0], theta[1])
    pbar = p0 - mass @ np.ones(2)
    zbar = np.asarray(nominal) - theta
    return (
        0.5 * pbar @ np.linalg.solve(mass, pbar)
        + 0.5 * kp * q0 @ q0
        + 0.5 * np.sum(zbar**2 / np.asarray(ka))
    )


def settling_by_hand(ts, norms, tol):
    """When ``||qbar||`` last comes down through `tol` (linear interpolation), inf if
    the last sample is above it, ts[0] if none is."""
    above = np.flatnonzero(norms > tol)
    if above.size == 0:
        return ts[0]
    last = above[-1]
    if last == ts.size - 1:
        return np.inf
    e0, e1 = norms[last], norms[last + 1]
    return ts[last] + (e0 - tol) / (e0 - e1) * (ts[last + 1] - ts[last])


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The default run: what every flag below is compared with."""
    return montecarlo(tmp_path_factory.mktemp("base") / "mc")


# -- the solver: --rtol, --atol, --fixed-step ----------------------------------------------


@pytest.mark.slow
def test_rtol_and_atol_reach_the_step_size_controller(base, tmp_path, monkeypatch):
    options = []
    real_monte_carlo = phadapt.monte_carlo

    def spy(*args, **kwargs):
        options.append(kwargs["options"])
        return real_monte_carlo(*args, **kwargs)

    monkeypatch.setattr(phadapt, "monte_carlo", spy)
    results, _, arguments = montecarlo(tmp_path / "mc", "--rtol", "1e-3", "--atol", "1e-4")
    assert arguments["rtol"] == 1e-3 and arguments["atol"] == 1e-4
    assert base[2]["rtol"] == 1e-6 and base[2]["atol"] == 1e-8  # JOB_DEFAULTS["batch"]
    (controller,) = {o.stepsize_controller for o in options}
    assert (controller.rtol, controller.atol) == (1e-3, 1e-4)
    # Looser than the defaults 1e-6, 1e-8: longer steps, fewer of them.
    steps, steps_default = results["num_steps"], base[0]["num_steps"]
    assert np.all(steps <= steps_default) and np.sum(steps) < np.sum(steps_default)
    assert np.all(results["status"] == 0)
    # Still a solve of the same members: the same draws, final errors close.
    np.testing.assert_array_equal(results["q0"], base[0]["q0"])
    np.testing.assert_allclose(results["qbar_final"], base[0]["qbar_final"], atol=1e-2)
    assert not np.array_equal(results["qbar_final"], base[0]["qbar_final"])


@pytest.mark.slow
def test_fixed_step_takes_t1_over_h_steps(base, tmp_path):
    results, _, arguments = montecarlo(tmp_path / "mc", "--fixed-step", "0.0625")
    assert arguments["fixed_step"] == 0.0625
    # Constant steps: exactly t1 / h = 16 per member, whatever the member; the PID
    # controller of the default run takes other, member-dependent counts.
    np.testing.assert_array_equal(results["num_steps"], 16)
    assert not np.all(base[0]["num_steps"] == 16)
    assert np.all(results["status"] == 0)
    np.testing.assert_allclose(results["qbar_final"], base[0]["qbar_final"], atol=1e-4)


@pytest.mark.parametrize("command", ["montecarlo", "compare"])
@pytest.mark.parametrize(
    "bad",
    [["--rtol", "-1e-6"], ["--rtol", "nan"], ["--atol", "0"], ["--atol", "inf"]]
    + [["--fixed-step", "0"], ["--fixed-step", "-0.01"], ["--settle-tol", "-1e-2"]],
)
def test_bad_solver_values_are_refused(command, bad, refused):
    line = refused(command, *bad)
    assert f"argument {bad[0]}: must be positive and finite, got {bad[1]}" in line


@pytest.mark.parametrize("command", ["montecarlo", "compare"])
@pytest.mark.parametrize("tolerance", [["--rtol", "1e-3"], ["--atol", "1e-3"]])
def test_fixed_step_with_tolerances_is_refused(command, tolerance, refused):
    """A constant step has no error control: a tolerance given with it would be ignored."""
    line = refused(command, "--fixed-step", "0.01", *tolerance)
    assert "--fixed-step takes no --rtol or --atol" in line


# -- what is kept: --settle-tol, --trajectories --------------------------------------------


@pytest.fixture(scope="module")
def kept(tmp_path_factory):
    """A run keeping the first two trajectories, settling within 0.5 rad."""
    out = tmp_path_factory.mktemp("kept") / "mc"
    results, summary, arguments = montecarlo(out, "--trajectories", "2", "--settle-tol", "0.5")
    with np.load(out / "trajectories.npz") as data:
        trajectories = {k: data[k] for k in data.files}
    return results, summary, arguments, trajectories


@pytest.mark.slow
def test_settle_tol_sets_the_settling_times(base, kept):
    results, summary, arguments, trajectories = kept
    assert arguments["settle_tol"] == 0.5 and summary["settle_tol"] == 0.5
    assert base[1]["settle_tol"] == 0.01
    # The settling time by hand from the kept ||qbar(t)||, with 0.5 rad.
    norms = np.linalg.norm(trajectories["qbar"], axis=-1)
    by_hand = [settling_by_hand(results["ts"], row, 0.5) for row in norms]
    np.testing.assert_allclose(results["settling_time"][:2], by_hand, rtol=1e-8)
    assert np.all(np.isfinite(results["settling_time"]))
    assert summary["n_not_settled"] == 0 and base[1]["n_not_settled"] == 4
    assert np.all(np.isinf(base[0]["settling_time"]))  # none within 0.01 rad by 1 s
    # Only the metric changed: the solves are the default run's.
    for name in ("ise", "qbar_final", "num_steps", "estimates_final"):
        np.testing.assert_array_equal(results[name], base[0][name])


@pytest.mark.slow
def test_trajectories_keeps_the_first_members(base, kept):
    results, _, arguments, trajectories = kept
    assert arguments["trajectories"] == 2
    np.testing.assert_array_equal(trajectories["index"], [0, 1])
    np.testing.assert_array_equal(trajectories["ts"], results["ts"])
    assert trajectories["q"].shape == (2, 11, 2) and trajectories["zhat"].shape == (2, 11, 4)
    # They are members 0 and 1: their inputs and final states are in results.npz.
    np.testing.assert_array_equal(trajectories["q"][:, 0], results["q0"][:2])
    np.testing.assert_array_equal(trajectories["p"][:, 0], results["p0"][:2])
    np.testing.assert_allclose(
        trajectories["qbar"][:, -1], results["qbar_final"][:2], rtol=1e-9
    )
    np.testing.assert_allclose(
        trajectories["estimates"][:, -1], results["estimates_final"][:2], rtol=1e-9
    )
    lyapunov = [
        lyapunov_initial_by_hand(results["q0"][i], results["p0"][i], results["params_real"][i])
        for i in range(2)
    ]
    np.testing.assert_allclose(trajectories["lyapunov"][:, 0], lyapunov, rtol=1e-12)


def test_negative_trajectories_is_refused(refused):
    line = refused("montecarlo", "--trajectories", "-1")
    assert "--trajectories must be >= 0" in line


# -- the law and the draws: --nominal, --p0-spread, --param-center ------------------------


@pytest.fixture(scope="module")
def nominal_run(tmp_path_factory):
    """The default run with law (30) instead of (33)-(34)."""
    return montecarlo(tmp_path_factory.mktemp("nominal") / "mc", "--nominal")


@pytest.mark.slow
def test_nominal_runs_the_nominal_law(base, nominal_run, paper):
    results, summary, arguments = nominal_run
    assert arguments["nominal"] is True
    assert summary["controller_law"] == "nominal" and summary["controller"] == "NominalTracking"
    assert base[1]["controller_law"] == "adaptive" and base[1]["controller"] == "AdaptivePH"
    # Law (30) does not adapt: every member ends with the nominal model it started from.
    nominal = np.asarray(paper[0].nominal)
    np.testing.assert_array_equal(results["estimates_final"], np.tile(nominal, (4, 1)))
    assert np.all(np.abs(base[0]["estimates_final"] - nominal).max(axis=1) > 0.1)
    np.testing.assert_array_equal(results["params_real"], base[0]["params_real"])
    assert not np.allclose(results["qbar_final"], base[0]["qbar_final"], atol=1e-3)


@pytest.mark.slow
def test_p0_spread_draws_the_initial_momentum(base, tmp_path):
    results, _, arguments = montecarlo(tmp_path / "mc", "--p0-spread", "0.3")
    assert arguments["p0_spread"] == 0.3
    p0 = results["p0"]
    assert np.all(np.abs(p0) <= 0.3) and np.min(np.abs(p0).max(axis=0)) > 0.05
    np.testing.assert_array_equal(base[0]["p0"], 0.0)  # the default: the paper's p(0) = 0
    # Only p(0) changed, and the solve started from it: H(0) by hand.
    for name in ("q0", "params_real"):
        np.testing.assert_array_equal(results[name], base[0][name])
    for run in (results, base[0]):
        by_hand = [
            lyapunov_initial_by_hand(run["q0"][i], run["p0"][i], run["params_real"][i])
            for i in range(4)
        ]
        np.testing.assert_allclose(run["lyapunov_initial"], by_hand, rtol=1e-12)
    assert not np.allclose(results["lyapunov_initial"], base[0]["lyapunov_initial"])


@pytest.mark.slow
def test_param_center_nominal_draws_around_the_nominal_values(base, tmp_path, paper):
    results, _, arguments = montecarlo(tmp_path / "mc", "--param-center", "nominal")
    assert arguments["param_center"] == "nominal" and base[2]["param_center"] == "real"
    system = paper[0]
    real, nominal = np.asarray(system.real), np.asarray(system.nominal)
    # theta = centre (1 + 0.2 u) with the same u: the nominal-centred draw is the real-
    # centred one rescaled (the nominal frictions 0 stay 0).
    np.testing.assert_allclose(
        results["params_real"], base[0]["params_real"] / real * nominal, rtol=1e-14
    )
    assert np.all(np.abs(results["params_real"][:, :2] / 1.2 - 1) <= 0.2)
    np.testing.assert_array_equal(results["params_real"][:, 2:], 0.0)
    by_hand = [
        lyapunov_initial_by_hand(results["q0"][i], results["p0"][i], results["params_real"][i])
        for i in range(4)
    ]
    np.testing.assert_allclose(results["lyapunov_initial"], by_hand, rtol=1e-12)


def test_bad_draws_are_refused(refused):
    line = refused("montecarlo", "--p0-spread", "-0.1")
    assert "argument --p0-spread: must be finite and >= 0, got -0.1" in line
    line = refused("montecarlo", "--p0-spread", ".1", "--ybar0-spread", ".1")
    assert "not allowed with" in line
    line = refused("montecarlo", "--param-center", "median")
    assert "argument --param-center: invalid choice: 'median'" in line


# -- reproduce: --kd, --ka ------------------------------------------------------------------


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """``reproduce(*extra)``: the summary.json and run.json arguments of a 1 s run."""
    root = tmp_path_factory.mktemp("reproduce")
    runs = {}

    def run(*extra):
        if extra not in runs:
            out = root / f"run{len(runs)}"
            assert main(["reproduce", "--out", str(out), "--t1", "1", *extra]) == 0
            manifest = json.loads((out / "run.json").read_text())
            runs[extra] = json.loads((out / "summary.json").read_text()), manifest["arguments"]
        return runs[extra]

    return run


@pytest.mark.slow
def test_kd_sets_the_damping_of_the_bound(reproduced):
    default, _ = reproduced()
    summary, arguments = reproduced("--kd", "5", "7")
    assert arguments["kd"] == [5.0, 7.0]
    # From q0 = p0 = 0 on the paper's arm H(0) = 7.5 + zbar^T Ka^-1 zbar / 2, which Kd
    # does not enter; the bound (45) is H(0) / lambda_min(D + Kd) with D = I.
    a, d = summary["adaptive"], default["adaptive"]
    h0 = lyapunov_initial_by_hand([0, 0], [0, 0], [1, 1, 1, 1])
    assert a["lyapunov_initial"] == pytest.approx(h0, rel=1e-12) == d["lyapunov_initial"]
    assert a["l2_bound"] == pytest.approx(h0 / (1 + 5), rel=1e-12)
    assert d["l2_bound"] == pytest.approx(h0 / (1 + 10), rel=1e-12)
    assert a["ybar_l2_squared"] <= a["l2_bound"]
    # Kd is a gain of both laws.
    for law in ("nominal", "adaptive"):
        assert not np.allclose(summary[law]["qbar_final"], default[law]["qbar_final"])


@pytest.mark.slow
def test_ka_sets_the_adaptation_gain(reproduced):
    default, _ = reproduced()
    summary, arguments = reproduced("--ka", "1", "2", "3", "4")
    assert arguments["ka"] == [1.0, 2.0, 3.0, 4.0]
    a, d = summary["adaptive"], default["adaptive"]
    h0 = lyapunov_initial_by_hand([0, 0], [0, 0], [1, 1, 1, 1], ka=[1, 2, 3, 4])
    assert a["lyapunov_initial"] == pytest.approx(h0, rel=1e-12)
    assert a["l2_bound"] == pytest.approx(h0 / 11, rel=1e-12)
    assert d["lyapunov_initial"] == pytest.approx(
        lyapunov_initial_by_hand([0, 0], [0, 0], [1, 1, 1, 1]), rel=1e-12
    )
    assert a["estimates_final"] != d["estimates_final"]
    # Ka is the adaptation gain only: the nominal law (30) is the same run.
    assert summary["nominal"] == default["nominal"]


def test_gains_refused_and_negative_numbers_accepted(refused):
    line = refused("reproduce", "--ka", "1", "2", "3")
    assert "argument --ka: expected 4 arguments" in line
    line = refused("reproduce", "--kd", "1", "-2")
    assert "argument --kd: must be positive and finite, got -2" in line
    line = refused("reproduce", "--kd", "1", "-2e-1")
    assert "argument --kd: must be positive and finite, got -2e-1" in line
    # A negative number in exponent notation is a value, not an option.
    args = build_parser().parse_args(["reproduce", "--out", "x", "--q0", "-1e-3", "0"])
    assert args.q0 == [-1e-3, 0.0]


# -- compare: --model ------------------------------------------------------------------------

#: The grid of `MC`, the nominal law only.
CMP = ["--n", "4", "--chunk", "4", "--t1", "1", "--num-save", "11", "--controllers", "nominal"]


@pytest.mark.slow
def test_model_selects_the_system_of_compare(tmp_path, nominal_run):
    from phadapt._cases import case

    out = tmp_path / "cmp"
    argv = ["compare", "--out", str(out), *CMP, "--model", "vertical_2r", "--settle-tol", "0.5"]
    assert main(argv) == 0
    arguments = json.loads((out / "run.json").read_text())["arguments"]
    assert arguments["model"] == "vertical_2r" and arguments["system"] == "vertical_2r"
    report = json.loads((out / "compare.json").read_text())
    assert report["settle_tol"] == 0.5
    (row,) = report["rows"]
    # The Python API on the arm in a vertical plane gives the same row.
    chosen = case("vertical_2r")
    grid = dict(n=4, chunk=4, t1=1.0, num_save=11, settle_tol=0.5)
    laws = phadapt.default_controllers(
        chosen.system, chosen.trajectory, chosen.gains, names=("nominal",)
    )
    comparison = phadapt.compare(chosen.system, laws, **grid)
    (vertical,) = comparison.rows()
    assert np.isfinite(vertical["settling_time_median"])
    # To rounding: the command compiles its one chunk per law for one evaluation.
    for name in ("ise_median", "peak_torque_max", "qbar_final_median", "settling_time_median"):
        assert row[name] == pytest.approx(vertical[name], rel=1e-12), name
    # The default planar arm on the same members (montecarlo --nominal) does not carry
    # its weight: other errors, smaller torques.
    planar = nominal_run[0]
    assert row["ise_median"] != pytest.approx(np.median(planar["ise"]), rel=1e-3)
    assert row["peak_torque_max"] > 2 * np.max(planar["peak_torque"])


def test_model_is_refused_with_another_system(refused):
    line = refused("compare", "--model", "nope")
    assert "argument --model: invalid choice: 'nope'" in line
    # Two systems: refused, not one of them silently dropped.
    for other in (["--system", "pendulum"], ["--urdf", "arm.urdf"]):
        line = refused("compare", *CMP, "--model", "vertical_2r", *other)
        assert "not allowed with argument" in line


# -- long ones: --sweep, --lr, --no-baseline -----------------------------------------------


@pytest.mark.slow
def test_sweep_writes_the_sec5_sweep(base, tmp_path, reproduced):
    out = tmp_path / "mc"
    _, _, arguments = montecarlo(out, "--sweep", "--settle-tol", "0.5")
    assert arguments["sweep"] is True and base[2]["sweep"] is False
    assert (out / "sweep.png").stat().st_size > 10_000
    findings = json.loads((out / "sweep.json").read_text())
    assert [f["velocity"] for f in findings] == ["p", "ybar"]
    for f in findings:
        assert f["radii"] == [0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0]
        assert f["t1"] == 1.0 and f["settle_tol"] == 0.5 and f["n_failed"] == 0
    # Radius 0 is reproduce's start: q0 = 0 with p0 = 0 ("p") or p0 = M(0) qd'(0) =
    # (10, 5) ("ybar"); its 16 directions are one member, solved here by `simulate`.
    for f, p0 in zip(findings, (("0", "0"), ("10", "5")), strict=True):
        qbar_final = reproduced("--p0", *p0)[0]["adaptive"]["qbar_final"]
        assert f["qbar_final_norm_median"][0] == pytest.approx(
            np.linalg.norm(qbar_final), rel=1e-4
        )


@pytest.mark.slow
def test_sweep_runs_the_loop_of_the_run(tmp_path, monkeypatch):
    """``--sweep`` sweeps the deployed loop of the main run (its sample rate, batching and
    chunk), not the paper's continuous one."""

    class Recorded(Exception):
        pass

    seen = []

    def record(system, controller, **kwargs):
        seen.append(kwargs)
        raise Recorded

    monkeypatch.setattr(phadapt.paper, "initial_error_sweep", record)
    out = tmp_path / "mc"
    deployed = ["--sample-rate", "100", "--batching", "per-member", "--sweep"]
    with pytest.raises(Recorded):
        main(["montecarlo", "--out", str(out), *MC, *deployed])
    (kwargs,) = seen
    assert kwargs["deployment"].sample_rate == 100.0
    assert kwargs["batching"] == "per-member" and kwargs["chunk"] == 4
    assert kwargs["t1"] == 1.0 and kwargs["num_save"] == 11


@pytest.mark.slow
def test_lr_sets_the_adam_step_and_no_baseline_skips_nelder_mead(tmp_path):
    """Adam's first step moves every log-gain by the learning rate (m/sqrt(v) = sign g);
    Nelder-Mead gets Adam's wall time."""
    args = ["--steps", "1", "--batch", "1", "--heldout", "1", "--t1", "0.5", "--no-progress"]
    reports = {}
    for name, extra in (("fast", ["--lr", "0.2", "--no-baseline"]), ("default", [])):
        out = tmp_path / name
        assert main(["tune", "--out", str(out), *args, *extra]) == 0
        arguments = json.loads((out / "run.json").read_text())["arguments"]
        reports[name] = json.loads((out / "tuning.json").read_text()), arguments
    for name, lr in (("fast", 0.2), ("default", 0.05)):
        report, arguments = reports[name]
        assert arguments["lr"] == lr  # run.json records the defaults that ran
        assert report["optimizer"] == {
            "name": "adam",
            "learning_rate": lr,
            "parameterization": "log",
            "gradient": "reverse",
        }
        assert report["tuned"]["best_step"] == 1  # the update lowered the training cost
        for gain in ("kp", "kd", "ka"):
            step = np.log(np.divide(report["final_gains"][gain], report["initial_gains"][gain]))
            np.testing.assert_allclose(np.abs(step), lr, rtol=1e-3)
    fast, default = reports["fast"][0], reports["default"][0]
    assert reports["fast"][1]["baseline"] == "none" and "baseline" not in fast
    baseline = default["baseline"]
    assert baseline["evaluations"] >= 1
    assert baseline["simulations"] == baseline["evaluations"]
    assert baseline["train_best"] <= default["loss_history"][0] * (1 + 1e-12)
    # Equal wall time: the search stops at the first evaluation past Adam's time.
    assert baseline["wall_time_s"] < default["gradient"]["wall_time_s"] + 5.0


@pytest.mark.parametrize("lr", ["0", "-0.05", "inf", "nan"])
def test_bad_learning_rate_is_refused(lr, refused):
    line = refused("tune", "--lr", lr)
    assert f"argument --lr: must be positive and finite, got {lr}" in line


@pytest.mark.parametrize(("n", "one_shot"), [("4", True), ("8", False)])
def test_compare_compiles_each_law_for_one_evaluation_when_it_is_one_chunk(
    n, one_shot, tmp_path, monkeypatch
):
    """With ``--n <= --chunk`` each law's program runs once: it is compiled for one
    evaluation (the automatic batching with ``compile_once``); with more chunks,
    optimised (the automatic batching)."""

    class Recorded(Exception):
        pass

    def spy(*args, batching=None, **kwargs):
        raise Recorded(batching is not None and batching.compile_once)

    monkeypatch.setattr(phadapt, "compare", spy)
    argv = ["compare", "--out", str(tmp_path / "cmp"), *CMP]
    argv[argv.index("--n") + 1] = n
    with pytest.raises(Recorded) as recorded:
        main(argv)
    assert recorded.value.args[0] is one_shot
