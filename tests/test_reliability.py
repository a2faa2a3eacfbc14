"""Nothing lost, nothing silently wrong (issue 15): atomic checkpoints and run folders,
resumable Monte Carlo, honest certificates and messages, faults injected at every write."""

import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phadapt
from phadapt._batch._checkpoint import ChunkStore
from phadapt._io import MANIFEST, RunFolder, read_manifest, write_text
from phadapt._tuning import TuningCost, tune
from phadapt._tuning._checkpoint import checkpoint_path
from phadapt.cli import main

TINY = TuningCost(horizon=1.0)
TUNE = dict(train_batch=2, heldout_batch=2, cost=TINY, progress=False, checkpoint_every=1)


@pytest.fixture(scope="module")
def case():
    system = phadapt.planar_2r()
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    return system, controller


def strict_json(path):
    """The JSON of `path`, refusing Infinity and NaN (not JSON)."""

    def refuse(name):
        raise ValueError(f"{path} holds {name}, which is not JSON")

    return json.loads(pathlib.Path(path).read_text(), parse_constant=refuse)


def leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


# -- 1, 6: the tuning checkpoint is one verified file -----------------------------------


class Killed(BaseException):
    """A kill, simulated: nothing catches it (as nothing survives SIGKILL)."""


def kill_at(monkeypatch, k, names=("replace", "rename")):
    """Make the k-th file rename (os.replace / os.rename: how every write becomes visible)
    raise `Killed`; returns the call counter."""
    calls = {"n": 0}
    for name in names:
        real = getattr(os, name)

        def faulty(*args, _real=real, **kwargs):
            calls["n"] += 1
            if calls["n"] == k:
                raise Killed
            return _real(*args, **kwargs)

        monkeypatch.setattr(os, name, faulty)
    return calls


def test_checkpoint_kill_and_corruption(case, tmp_path, monkeypatch):
    system, controller = case
    full = tune(system, controller, steps=3, checkpoint_dir=tmp_path / "full", **TUNE)
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["checkpoint.eqx"]
    # Killed while writing the step-2 checkpoint: the step-1 one is intact and resumes.
    split = tmp_path / "split"
    kill_at(monkeypatch, 2)
    with pytest.raises(Killed):
        tune(system, controller, steps=3, checkpoint_dir=split, **TUNE)
    monkeypatch.undo()
    assert [p.name for p in split.iterdir()] == ["checkpoint.eqx"]  # no temporary left
    resumed = tune(system, controller, steps=3, checkpoint_dir=split, resume=True, **TUNE)
    assert resumed.loss_history == full.loss_history
    leaves_equal(resumed.params, full.params)
    # Defect 6: fewer steps than the checkpoint is refused; more continues the run.
    with pytest.raises(ValueError, match="at step 3 and this run asks for steps=2"):
        tune(system, controller, steps=2, checkpoint_dir=split, resume=True, **TUNE)
    # A corrupt or truncated checkpoint names the file.
    path = checkpoint_path(split)
    data = path.read_bytes()
    for damaged in (data[:-3], data.replace(b'"step": 3', b'"step": 2'), b"garbage"):
        path.write_bytes(damaged)
        with pytest.raises(ValueError, match=str(path)):
            tune(system, controller, steps=3, checkpoint_dir=split, resume=True, **TUNE)


def test_tune_arguments_and_messages(case):
    system, controller = case
    for bad in (dict(learning_rate=-0.5), dict(learning_rate=np.nan), dict(checkpoint_every=0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            tune(system, controller, steps=1, **{**TUNE, **bad})
    # lr 1e6: the cause is the learning rate, not "kp must be positive definite".
    with pytest.raises(RuntimeError, match="finite range.*lower the learning rate"):
        tune(system, controller, steps=2, **{**TUNE, "learning_rate": 1e6})
    # A step budget too small for the horizon: advise max_steps, not the learning rate.
    short = {
        "cost": TuningCost(horizon=1.0),
        "options": phadapt.solver_options("tuning", max_steps=3),
    }
    with pytest.raises(RuntimeError, match="MAX_STEPS_REACHED.*raise `max_steps`") as err:
        tune(system, controller, steps=1, **{**TUNE, **short})
    assert "learning rate" not in str(err.value)
    # Defect 5: held-out failures are counted, the cost is None, never inf.
    result = tune(system, controller, steps=0, **{**TUNE, **short})
    assert result.heldout == {
        "initial": None,
        "failed_initial": 2,
        "final": None,
        "failed_final": 2,
    }


# -- 2, 10: gains and systems refuse what makes certificates false -----------------------


def test_gains_refuse_non_symmetric_and_non_finite():
    eye = np.eye(2)
    for name, bad in (
        ("kp", dict(kp=[[20.0, 15.0], [-15.0, 20.0]])),
        ("kd", dict(kd=[[10.0, 1.0], [0.0, 10.0]])),
        ("ka", dict(ka=np.eye(4) + np.triu(np.ones((4, 4)), 1) * 0.1)),
    ):
        gains = {"kp": 20 * eye, "kd": 10 * eye, "ka": np.eye(4), **bad}
        with pytest.raises(ValueError, match=f"`{name}` must be symmetric"):
            phadapt.Gains(**gains)
    with pytest.raises(ValueError, match="`kp` must be finite"):
        phadapt.Gains(np.diag([0.0, np.inf]), eye, np.eye(4))
    phadapt.Gains(20 * eye, 10 * eye, np.eye(4))  # symmetric PD is fine


def test_system_refuses_nan_constant():
    with pytest.raises(ValueError, match="constant `g`"):
        phadapt.MechanicalSystem(
            lambda q, p: jnp.diag(jnp.stack([p["m"], p["m"]])),
            uncertain={"m": (1.0, 1.0)},
            constants={"g": np.nan},
            dof=2,
        )


# -- 7: failures named by their cause ------------------------------------------------------


def test_overflow_is_non_finite_not_max_steps(case):
    system, controller = case
    with pytest.raises(RuntimeError, match="NON_FINITE after 0 steps.*will not help"):
        phadapt.simulate(system, controller, q0=[1e300, 0.0], t1=1.0, num_save=5)
    sol = phadapt.simulate(system, controller, q0=[1e300, 0.0], t1=1.0, num_save=5, throw=False)
    assert sol.status == phadapt.Status.NON_FINITE


def test_solver_options_refuse_nonsense():
    for kwargs, match in (
        (dict(rtol=-1e-6), "rtol"),
        (dict(atol=0.0), "atol"),
        (dict(max_steps=0), "max_steps"),
        (dict(fixed_step=-0.01), "fixed_step"),
    ):
        with pytest.raises(ValueError, match=match):
            phadapt.solver_options(**kwargs)


# -- 3: run folders are one unit ----------------------------------------------------------


def fake_run(out, files, **kwargs):
    folder = RunFolder(out, "fake", **kwargs)
    for name, text in files.items():
        write_text(folder.path(name), text)
    return folder.commit(), folder.run_id


def assert_complete(folder, run_id=None):
    """`folder` is one complete run: its manifest lists exactly its files, and every JSON
    file that records a run id records the manifest's."""
    folder = pathlib.Path(folder)
    manifest = read_manifest(folder)
    assert manifest is not None and manifest["complete"], folder
    assert run_id is None or manifest["run_id"] == run_id
    present = {
        p.relative_to(folder).as_posix(): p.stat().st_size
        for p in folder.rglob("*")
        if p.is_file() and p.name != MANIFEST
    }
    assert present == manifest["files"]
    for name in present:
        if name.endswith(".json"):
            assert (
                strict_json(folder / name).get("run_id", manifest["run_id"])
                == (manifest["run_id"])
            )
    return manifest


def test_run_folder_refuses_mixing(tmp_path):
    out = tmp_path / "out"
    final, first = fake_run(out, {"a.json": "{}"})
    assert final == out and assert_complete(out, first)["command"] == "fake"
    with pytest.raises(ValueError, match="holds run .* --overwrite"):
        RunFolder(out, "fake")
    # A second run in progress (or killed) holds OUT.partial: a third is refused.
    RunFolder(out, "fake", overwrite=True)
    with pytest.raises(ValueError, match="unfinished run .* --resume"):
        RunFolder(out, "fake")
    _, second = fake_run(out, {"b.json": "{}"}, overwrite=True)
    manifest = assert_complete(out, second)
    assert set(manifest["files"]) == {"b.json"} and second != first
    assert not (tmp_path / "out.partial").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    for kwargs in ({}, {"overwrite": True}):
        with pytest.raises(ValueError, match="not a phadapt run"):
            RunFolder(tmp_path / "mine", "fake", **kwargs)
    (tmp_path / "file").write_text("")
    for bad, match in (("", "empty"), (tmp_path / "file", "not a folder")):
        with pytest.raises(ValueError, match=match):
            RunFolder(bad, "fake")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_read_only_location_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="permission denied"):
            RunFolder(locked / "out", "fake")
    finally:
        locked.chmod(0o700)


def test_run_folder_fault_at_every_write(tmp_path, monkeypatch):
    """Killed at the k-th rename, for every k: OUT is the old complete run."""
    out = tmp_path / "out"
    _, old = fake_run(out, {"a.json": "{}", "b.bin": "x"})
    k = 1
    while True:
        calls = kill_at(monkeypatch, k)
        try:
            _, new = fake_run(out, {"c.json": "{}", "d.bin": "y"}, overwrite=True)
        except Killed:
            monkeypatch.undo()
            assert_complete(out, old)
            k += 1
            continue
        monkeypatch.undo()
        assert calls["n"] == k - 1 and k > 4
        assert_complete(out, new)
        break


# -- 4, 9: Monte Carlo keeps its chunks and resumes bitwise ------------------------------

MC = dict(key=jax.random.key(3), t1=2.0, num_save=11, progress=False)


def test_monte_carlo_resumes_bitwise(case, tmp_path, monkeypatch):
    system, controller = case
    whole = phadapt.monte_carlo(system, controller, 5, chunk=2, **MC)
    chunks = tmp_path / "chunks"
    saves = {"n": 0}
    real_save = ChunkStore.save

    def kill_after_first(self, start, metrics):
        saves["n"] += 1
        if saves["n"] == 2:
            raise Killed
        real_save(self, start, metrics)

    monkeypatch.setattr(ChunkStore, "save", kill_after_first)
    with pytest.raises(Killed):
        phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    monkeypatch.undo()
    assert len(list(chunks.glob("chunk-*.ckpt"))) == 1
    resumed = phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    leaves_equal(resumed.metrics, whole.metrics)
    assert len(list(chunks.glob("chunk-*.ckpt"))) == 3
    # Another configuration is refused, naming what differs; a damaged chunk names its file.
    with pytest.raises(ValueError, match="another chunk"):
        phadapt.monte_carlo(system, controller, 5, chunk=3, checkpoint_dir=chunks, **MC)
    with pytest.raises(ValueError, match="arrays_sha256"):
        phadapt.monte_carlo(
            system,
            controller,
            5,
            chunk=2,
            checkpoint_dir=chunks,
            **{**MC, "key": jax.random.key(4)},
        )
    last = sorted(chunks.glob("chunk-*.ckpt"))[-1]
    last.write_bytes(b"PK broken")
    with pytest.raises(ValueError, match=last.name):
        phadapt.monte_carlo(system, controller, 5, chunk=2, checkpoint_dir=chunks, **MC)
    # Defect 9: another chunk size agrees to rounding (the documented guarantee).
    other = phadapt.monte_carlo(system, controller, 5, chunk=5, **MC)
    np.testing.assert_array_equal(other.status, whole.status)
    for name in ("qbar_final", "estimates_final", "ise", "settling_time"):
        np.testing.assert_allclose(getattr(other, name), getattr(whole, name), rtol=1e-9)


def test_monte_carlo_refuses_up_front(case, tmp_path, monkeypatch, capsys):
    def never(*args, **kwargs):
        raise AssertionError("computed before checking --out")

    monkeypatch.setattr(phadapt, "monte_carlo", never)
    (tmp_path / "file").write_text("")
    for out, match in (("", "empty"), (str(tmp_path / "file"), "not a folder")):
        assert main(["montecarlo", "--out", out, "--n", "2", "--no-progress"]) == 1
        assert match in capsys.readouterr().err
    with pytest.raises(ValueError, match="GB"):
        phadapt._batch.check_memory(case[0], 10**12, 401)
    assert main(["montecarlo", "--out", str(tmp_path / "x"), "--n", str(10**12)]) == 1


@pytest.mark.parametrize("command", ["montecarlo", "tune", "compare"])
def test_seed_out_of_range_is_refused_by_the_parser(command, capsys):
    with pytest.raises(SystemExit) as refused:
        main([command, "--out", "x", "--seed", "99999999999999999999999"])
    assert refused.value.code == 2
    assert "--seed: must lie in" in capsys.readouterr().err


def test_compare_num_save_one_is_a_clear_error(tmp_path, capsys):
    assert main(["compare", "--out", str(tmp_path / "c"), "--num-save", "1"]) == 1
    assert "--num-save must be at least 2" in capsys.readouterr().err


# -- every file a command writes: kill at each, then resume or refuse ----------------------

COMMANDS = {
    "montecarlo": ["--n", "3", "--t1", "1", "--num-save", "11", "--chunk", "2"]
    + ["--compare-n", "0", "--no-progress"],
    "reproduce": ["--t1", "1"],
    "compare": ["--n", "2", "--t1", "1", "--num-save", "11", "--controllers", "nominal"],
    "tune": ["--steps", "2", "--batch", "1", "--heldout", "1", "--t1", "0.5"]
    + ["--no-baseline", "--no-progress"],
}
RESUMABLE = ("montecarlo", "tune")
RESULTS = {"montecarlo": "results.npz", "reproduce": "summary.json"}
RESULTS |= {"compare": "compare.json", "tune": "tuning.json"}


def result_of(command, out):
    if command == "montecarlo":
        with np.load(out / "results.npz") as data:
            return {k: data[k] for k in data.files}
    report = strict_json(out / RESULTS[command])
    for volatile in ("run_id", "wall_time_s", "gradient"):
        report.pop(volatile, None)
    return report


def assert_same(a, b):
    if isinstance(a, dict) and a and isinstance(next(iter(a.values())), np.ndarray):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    else:
        assert a == b


@pytest.mark.parametrize("command", list(COMMANDS))
def test_kill_at_every_write_of_a_command(command, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    args = [command, "--out", str(out), *COMMANDS[command]]
    assert main(args) == 0
    reference = result_of(command, out)
    old = assert_complete(out)["run_id"]
    k = 1
    while True:
        calls = kill_at(monkeypatch, k)
        try:
            code = main([*args, "--overwrite"])
        except Killed:
            monkeypatch.undo()
            assert_complete(out, old)  # the old complete run, untouched
            # A plain rerun is refused with the reason; --resume (or --overwrite) goes on.
            assert main(args) == 1
            err = capsys.readouterr().err
            assert "unfinished run" in err or "holds run" in err
            if command in RESUMABLE:
                assert main([command, "--resume", str(out), *COMMANDS[command]]) == 0
            else:
                assert main([*args, "--overwrite"]) == 0
            old = assert_complete(out)["run_id"]
            assert_same(result_of(command, out), reference)
            k += 1
            continue
        monkeypatch.undo()
        assert code == 0 and calls["n"] == k - 1 and k > 5
        assert_complete(out)
        break


@pytest.mark.filterwarnings("error::UserWarning")  # no degenerate figure either
def test_montecarlo_all_failed_exits_non_zero(tmp_path, capsys):
    out = tmp_path / "mc"
    args = ["montecarlo", "--out", str(out), "--n", "2", "--t1", "1", "--num-save", "5"]
    assert main([*args, "--max-steps", "2", "--compare-n", "0", "--no-progress"]) == 1
    assert "all 2 members failed" in capsys.readouterr().err
    assert strict_json(out / "summary.json")["n_failed"] == 2  # written all the same
    assert (out / "envelope.png").stat().st_size > 0


def test_envelope_of_failed_runs_says_so():
    """A run with no successful member is named in the legend, not drawn as NaN; the
    others are drawn as usual."""
    import equinox as eqx

    from phadapt.plot import plot_envelope

    case = phadapt.case("planar_2r")
    controller = phadapt.AdaptivePH(case.system, case.trajectory, case.gains)
    ok = phadapt.monte_carlo(case.system, controller, 3, t1=1.0, num_save=5, progress=False)
    failed = eqx.tree_at(lambda r: r.metrics.status, ok, np.full_like(ok.status, 1))
    assert not failed.succeeded.any() and ok.succeeded.all()
    for results, drawn in (({"a": failed}, 0), ({"a": ok, "b": failed}, 1)):
        fig = plot_envelope(results)
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any(lab.endswith("all 3 members failed") for lab in labels)
        assert sum(lab.endswith("median (n=3)") for lab in labels) == drawn
        assert np.isfinite(ax.get_ylim()).all() and ax.get_ylim()[0] < ax.get_ylim()[1]


def test_tune_unusable_result_exits_non_zero(tmp_path, monkeypatch, capsys):
    import phadapt._tuning._run as tuning

    def failing(labelled, *args):
        return {"initial": 0.1, "failed_initial": 0, "final": None, "failed_final": 1}

    monkeypatch.setattr(tuning, "heldout_costs", failing)
    out = tmp_path / "t"
    assert main(["tune", "--out", str(out), *COMMANDS["tune"]]) == 1
    captured = capsys.readouterr()
    assert "-> failed (1 of 1 members)" in captured.out
    assert "not usable" in captured.err
    report = strict_json(out / "tuning.json")
    assert report["heldout"]["final"] is None
    # Defect 6 at the command line: a resume with fewer steps is refused.
    monkeypatch.undo()
    fewer = ["--steps", "1", *COMMANDS["tune"][2:]]
    assert main(["tune", "--resume", str(out), *fewer]) == 1
    assert "at step 2 and this run asks for steps=1" in capsys.readouterr().err


def test_nan_mode_checks_are_counted_across_threads():
    """`checks_without_callbacks` entered in two threads at once: both trace in "nan"
    mode until the last leaves, which restores equinox's own function."""
    import threading

    import equinox._errors as errors

    from phadapt._compile import checks_without_callbacks

    original = errors.branched_error_if_impl_jit
    inside, release = threading.Barrier(2), threading.Event()
    seen = []

    def worker():
        with checks_without_callbacks():
            inside.wait()
            release.wait()
            seen.append(errors.branched_error_if_impl_jit is not original)

    thread = threading.Thread(target=worker)
    thread.start()
    with checks_without_callbacks():
        inside.wait()
        release.set()
        thread.join()  # the worker left first: still patched for this thread
        seen.append(errors.branched_error_if_impl_jit is not original)
    assert seen == [True, True] or os.environ.get("EQX_ON_ERROR")
    assert errors.branched_error_if_impl_jit is original


def test_a_batch_in_a_thread_stops_between_chunks(tmp_path, monkeypatch):
    """`monte_carlo(stop=event)`: a Monte Carlo in a thread whose event is set (here once its first
    chunk is on the host) raises `Stopped` before its next chunk; the finished chunk is
    checkpointed and a later run resumes from it, equal to an uninterrupted run."""
    import threading

    import phadapt._batch._engine as engine

    system = phadapt.planar_2r()
    law = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    kwargs = dict(t1=0.5, num_save=3, chunk=2, progress=False)
    reference = phadapt.monte_carlo(system, law, 6, **kwargs)
    event, outcome = threading.Event(), {}
    host_part = engine._host_part

    def first_then_stop(*args):
        event.set()
        return host_part(*args)

    monkeypatch.setattr(engine, "_host_part", first_then_stop)

    def run():
        try:
            phadapt.monte_carlo(system, law, 6, checkpoint_dir=tmp_path, stop=event, **kwargs)
        except engine.Stopped as error:
            outcome["error"] = error

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    monkeypatch.undo()
    assert isinstance(outcome.get("error"), engine.Stopped)
    saved = [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix == ".ckpt"]
    assert len(saved) == 1
    resumed = phadapt.monte_carlo(system, law, 6, checkpoint_dir=tmp_path, **kwargs)
    np.testing.assert_array_equal(resumed.ise, reference.ise)


def test_the_comparison_starts_once_the_main_run_has_traced_and_lowered():
    """`monte_carlo(traced=event)` sets it once the main thread has traced and lowered its
    first chunk (not during the trace, and not only when the run ends); `_Alongside`
    starts its work only then, and a comparison stopped before it started returns at
    once, never running."""
    import threading

    import jax

    import phadapt._batch._engine as engine
    from phadapt.cli._montecarlo import _Alongside

    system = phadapt.planar_2r()
    law = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    event, seen = threading.Event(), []
    original = engine._chunk

    def chunk(*args, **kwargs):
        seen.append(("tracing", event.is_set()))
        out = original(*args, **kwargs)
        seen.append(("traced", event.is_set()))
        return out

    def lowered(name, duration, **kwargs):  # called after the engine's own listener
        if name == engine.LOWERED_EVENT and threading.current_thread() is main:
            seen.append(("lowered", event.is_set()))

    main = threading.current_thread()
    started = []
    alongside = _Alongside(event, lambda stop: started.append(len(seen)) or "done")
    jax.monitoring.register_event_duration_secs_listener(lowered)
    try:
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(engine, "_chunk_jit", engine.host_checked_jit(chunk))
            phadapt.monte_carlo(
                system, law, 2, t1=0.2, num_save=3, progress=False, traced=event
            )
            assert event.is_set()
    finally:
        jax.monitoring.unregister_event_duration_listener(lowered)
    # Programs lowered while the chunk traces do not count; the chunk's own lowering,
    # right after its trace, sets the event.
    events = seen[seen.index(("tracing", False)) :]
    traced = events.index(("traced", False))
    assert all(entry == ("lowered", False) for entry in events[1:traced])
    assert events[traced + 1] == ("lowered", True)
    assert alongside.result() == "done" and started[0] >= 2

    never = []
    stopped = _Alongside(threading.Event(), lambda stop: never.append(1))
    stopped.stop()
    with pytest.raises(engine.Stopped):
        stopped.result()
    assert never == []


def test_the_manifest_names_the_version_of_a_source_checkout(monkeypatch):
    """Run from a checkout that is not installed, run.json still names the version
    (pyproject.toml's), as ``phadapt.__version__`` does."""
    import importlib.metadata
    import tomllib

    from phadapt._io import _versions

    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    pyproject = pathlib.Path(phadapt.__file__).resolve().parents[1] / "pyproject.toml"
    if not pyproject.exists():
        pytest.skip("phadapt is imported from an installed copy, not a checkout")
    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    expected = tomllib.loads(pyproject.read_text())["project"]["version"]
    assert _versions()["phadapt_version"] == expected
