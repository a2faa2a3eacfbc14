"""A run folder is phadapt's own: a refused command leaves the disk as it was, a folder
of another command, of the user or of a live run is refused in one line, run.json says
what the folder holds, and a refused input or an interrupt gives its exit status."""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import strict_json
from test_run_folders import COMMANDS, assert_complete, fake_run

import phadapt
from phadapt._io import LOCK, RunFolder, read_manifest, write_text
from phadapt.cli import build_parser, main

MC = COMMANDS["montecarlo"]


def never(*args, **kwargs):
    raise AssertionError("computed before the input was refused")


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("phadapt: error: "), err
    for needle in needles:
        assert needle in err[0], err
    return err[0]


def complete_run(out, command, files, **kwargs):
    """A complete run of `command` in `out` holding `files`."""
    folder = RunFolder(out, command, **kwargs)
    for name, text in files.items():
        write_text(folder.path(name), text)
    folder.commit()
    return folder.run_id


def unfinished(out, command, **kwargs):
    """An unfinished run of `command` in ``out.partial``, as a kill leaves it."""
    folder = RunFolder(out, command, **kwargs)
    write_text(folder.path("a.json"), "{}")
    return folder


def snapshot(folder):
    folder = pathlib.Path(folder)
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- 7: a refused resume touches nothing -------------------------------------------------


def test_refused_resume_creates_no_partial(tmp_path, monkeypatch, capsys):
    out = tmp_path / "keep"
    _, run_id = fake_run(out, {"results.npz": "64 members"})
    before = snapshot(out)
    with pytest.raises(ValueError, match="complete run: nothing to resume"):
        RunFolder(out, "fake", resume=True)
    assert not (tmp_path / "keep.partial").exists()
    # At the command line: the refused resume, then one with other members, are refused
    # before anything is computed, and the complete run stays.
    run_id = complete_run(out, "montecarlo", {"results.npz": "64"}, overwrite=True)
    before = snapshot(out)
    monkeypatch.setattr(phadapt, "monte_carlo", never)
    for args in (MC, [*MC, "--n", "16", "--seed", "99"]):
        assert main(["montecarlo", *args, "--resume", str(out)]) == 2
        one_line_error(capsys, "nothing to resume", "--overwrite")
        assert not (tmp_path / "keep.partial").exists()
    assert snapshot(out) == before and read_manifest(out)["run_id"] == run_id


def test_input_refused_after_the_folder_leaves_none(tmp_path, monkeypatch, capsys):
    """A refusal that comes once OUT.partial is made (the API's own checks) removes it;
    an unfinished run that a refused resume continued stays."""

    def refuses(*args, **kwargs):
        raise ValueError("`t1` must be positive")

    monkeypatch.setattr(phadapt, "monte_carlo", refuses)
    out = tmp_path / "mc"
    assert main(["montecarlo", *MC, "--out", str(out)]) == 2
    one_line_error(capsys, "`t1` must be positive")
    assert list(tmp_path.iterdir()) == []
    unfinished(out, "montecarlo")
    before = snapshot(tmp_path / "mc.partial")
    assert main(["montecarlo", *MC, "--resume", str(out)]) == 2
    assert snapshot(tmp_path / "mc.partial").keys() == before.keys()


def test_tune_extends_only_a_run_with_its_checkpoint(tmp_path):
    out = tmp_path / "t"
    complete_run(out, "tune", {"tuning.json": "{}"})
    with pytest.raises(ValueError, match="without checkpoint.eqx"):
        RunFolder(out, "tune", resume=True, extend=("checkpoint.eqx",))
    assert not (tmp_path / "t.partial").exists()


# -- 8: a run is resumed only by its own command -----------------------------------------


def test_resume_refuses_another_commands_run(tmp_path, monkeypatch, capsys):
    mc, tu = tmp_path / "mc", tmp_path / "tu"
    unfinished(mc, "montecarlo")
    unfinished(tu, "tune")
    with pytest.raises(ValueError, match="run of `phadapt montecarlo`, not of `phadapt tune`"):
        RunFolder(mc, "tune", resume=True)
    before = {f: snapshot(f.with_name(f.name + ".partial")) for f in (mc, tu)}
    monkeypatch.setattr(phadapt, "monte_carlo", never)
    monkeypatch.setattr(phadapt, "tune", never)
    assert main(["tune", *COMMANDS["tune"], "--resume", str(mc)]) == 2
    one_line_error(capsys, "`phadapt montecarlo`", "not of `phadapt tune`")
    assert main(["montecarlo", *MC, "--resume", str(tu)]) == 2
    one_line_error(capsys, "`phadapt tune`", "not of `phadapt montecarlo`")
    assert {f: snapshot(f.with_name(f.name + ".partial")) for f in (mc, tu)} == before
    # A complete run too: a tune run (with its checkpoint) is not a Monte Carlo's.
    done = tmp_path / "done"
    complete_run(done, "montecarlo", {"checkpoint.eqx": "x"})
    with pytest.raises(ValueError, match="`phadapt montecarlo`, not of `phadapt tune`"):
        RunFolder(done, "tune", resume=True, extend=("checkpoint.eqx",))
    assert not (tmp_path / "done.partial").exists()


# -- 9: run.json describes what the folder holds -------------------------------------------


def test_manifest_records_the_attempt_that_completed_the_run(tmp_path):
    out = tmp_path / "out"
    first = unfinished(out, "fake", arguments={"trajectories": 0, "seed": 1})
    second = RunFolder(out, "fake", resume=True, arguments={"trajectories": 1, "seed": 1})
    third = RunFolder(out, "fake", resume=True, arguments={"trajectories": 2, "seed": 1})
    write_text(third.path("trajectories.npz"), "kept")
    third.commit()
    manifest = assert_complete(out, first.run_id)
    assert second.run_id == third.run_id == first.run_id
    assert manifest["arguments"] == {"trajectories": 2, "seed": 1}
    earlier = [a["arguments"]["trajectories"] for a in manifest["earlier_attempts"]]
    assert earlier == [0, 1]
    assert set(manifest["files"]) == {"a.json", "trajectories.npz"}


@pytest.mark.slow
def test_resumed_montecarlo_records_its_own_arguments(tmp_path):
    from phadapt.cli._args import recorded_arguments

    out = tmp_path / "mc"
    killed = build_parser().parse_args(["montecarlo", "--out", str(out), *MC])
    RunFolder(out, "montecarlo", arguments=recorded_arguments(killed))  # killed at once
    assert main(["montecarlo", "--resume", str(out), *MC, "--trajectories", "2"]) == 0
    manifest = assert_complete(out)
    assert (
        manifest["arguments"]["trajectories"] == 2 and "trajectories.npz" in manifest["files"]
    )
    assert manifest["earlier_attempts"][0]["arguments"]["trajectories"] == 0


# -- 10: only phadapt's own folders and temporary files ------------------------------------


def victim_folder(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / ".notes.tmp").write_text("mine")
    (victim / ".a.json.x1y2z3w4.tmp").write_text("mine too")
    (victim / "notes.txt").write_text("keep me")
    return victim


def test_symlinks_and_foreign_partials_are_refused(tmp_path, capsys):
    victim = victim_folder(tmp_path)
    before = snapshot(victim)
    (tmp_path / "x.partial").symlink_to(victim)
    (tmp_path / "y").symlink_to(victim)
    for out, kwargs in [
        (tmp_path / "x", {"resume": True}),
        (tmp_path / "x", {}),
        (tmp_path / "x", {"overwrite": True}),
        (tmp_path / "y", {}),
    ]:
        with pytest.raises(ValueError, match="symbolic link"):
            RunFolder(out, "fake", **kwargs)
    assert main(["montecarlo", *MC, "--resume", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "symbolic link")
    (tmp_path / "x.partial").unlink()
    # A real folder named z.partial that is not a phadapt run: refused, kept.
    (tmp_path / "z.partial").mkdir()
    (tmp_path / "z.partial" / "notes.txt").write_text("keep me")
    for kwargs in ({"resume": True}, {"overwrite": True}, {}):
        with pytest.raises(ValueError, match="not a phadapt run"):
            RunFolder(tmp_path / "z", "fake", **kwargs)
    assert (tmp_path / "z.partial" / "notes.txt").read_text() == "keep me"
    assert snapshot(victim) == before


def test_resume_deletes_only_phadapt_temporary_files(tmp_path):
    out = tmp_path / "out"
    folder = unfinished(out, "fake")
    victim = victim_folder(tmp_path)
    before = snapshot(victim)
    (folder.dir / "linked").symlink_to(victim, target_is_directory=True)
    (folder.dir / ".notes.tmp").write_text("the user's")
    ours = folder.dir / "chunks" / ".chunk-0.ckpt.phadapt-ab12cd34.tmp"
    ours.parent.mkdir()
    ours.write_text("half written")
    RunFolder(out, "fake", resume=True)
    assert not ours.exists() and (folder.dir / ".notes.tmp").read_text() == "the user's"
    assert snapshot(victim) == before  # not followed through the link


def test_a_partial_killed_before_its_manifest_is_taken_on(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "out.partial").mkdir()
    (tmp_path / "out.partial" / ".run.json.phadapt-0a1b2c3d.tmp").write_text("{")
    folder = RunFolder(out, "fake", resume=True)
    assert folder.commit() == out and set(assert_complete(out)["files"]) == set()
    # Killed between its lock and its manifest: the lock names the command.
    (RunFolder(out, "fake", overwrite=True).dir / "run.json").unlink()
    with pytest.raises(ValueError, match="run of `phadapt fake`, not of `phadapt other`"):
        RunFolder(out, "other", resume=True)
    RunFolder(out, "fake", resume=True).commit()
    assert_complete(out)


# -- 11: a live run's folder is its own ------------------------------------------------------


def hold_lock(partial, pid, host=None):
    lock = {"run_id": "R-live", "pid": pid, "host": host or socket.gethostname()}
    (partial / LOCK).write_text(json.dumps(lock))


def test_a_live_run_is_not_overwritten_or_resumed(tmp_path, capsys):
    out = tmp_path / "out"
    folder = unfinished(out, "montecarlo")
    hold_lock(folder.dir, os.getppid())  # a process that is alive, not this one
    before = snapshot(folder.dir)
    for kwargs in ({"overwrite": True}, {"resume": True}, {}):
        with pytest.raises(ValueError, match=f"Run R-live \\(pid {os.getppid()} on .*writing"):
            RunFolder(out, "montecarlo", **kwargs)
    assert main(["montecarlo", *MC, "--out", str(out), "--overwrite"]) == 2
    one_line_error(capsys, "R-live", "is writing")
    assert snapshot(folder.dir) == before
    hold_lock(folder.dir, os.getpid(), host="elsewhere")  # cannot tell: alive
    with pytest.raises(ValueError, match="on elsewhere"):
        RunFolder(out, "montecarlo", overwrite=True)
    ended = subprocess.Popen(["true"])
    ended.wait()
    hold_lock(folder.dir, ended.pid)  # stale: its process has ended
    resumed = RunFolder(out, "montecarlo", resume=True)
    assert json.loads((folder.dir / LOCK).read_text())["pid"] == os.getpid()
    resumed.commit()
    assert not (out / LOCK).exists() and LOCK not in assert_complete(out)["files"]


HOLDER = """
import sys
from phadapt._io import RunFolder
folder = RunFolder(sys.argv[1], "fake")
print(folder.run_id, flush=True)
sys.stdin.read()
folder.commit()
"""


@pytest.mark.slow
def test_overwrite_while_another_process_writes(tmp_path):
    out = tmp_path / "out"
    live = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        run_id = live.stdout.readline().strip()
        with pytest.raises(ValueError, match=f"Run {run_id} \\(pid {live.pid} "):
            RunFolder(out, "fake", overwrite=True)
        live.stdin.close()
        assert live.wait(60) == 0
    finally:
        live.kill()
    assert_complete(out, run_id)  # the live run committed its own folder


# -- 16: exit statuses ---------------------------------------------------------------------

REFUSED = {
    "delay": (
        ["montecarlo", "--sample-rate", "100", "--delay-samples", "-1"],
        "--delay-samples",
    ),
    "torque": (["montecarlo", "--torque-limit", "1", "2", "3"], "--torque-limit"),
    "trajectories": (["montecarlo", "--trajectories", "-1"], "--trajectories"),
    "compare-n": (["montecarlo", "--compare-n", "-5"], "--compare-n"),
    "num-save": (["montecarlo", "--num-save", "1"], "--num-save"),
    "compare num-save": (["compare", "--num-save", "1"], "--num-save"),
    "fixed-step": (["montecarlo", "--fixed-step", "0.01", "--rtol", "1e-3"], "--fixed-step"),
    "compare fixed-step": (["compare", "--fixed-step", "0.01", "--rtol", "1e-3"], "--rtol"),
    "tune fixed-step": (["tune", "--fixed-step", "0.01", "--rtol", "1e-3"], "--rtol"),
}


@pytest.mark.parametrize("argv, needle", REFUSED.values(), ids=REFUSED)
def test_refused_options_exit_2_before_anything(argv, needle, tmp_path, monkeypatch, capsys):
    for name in ("monte_carlo", "compare", "tune"):
        monkeypatch.setattr(phadapt, name, never)
    out = tmp_path / "out"
    members = [] if argv[0] == "tune" else ["--n", "2"]
    assert main([*argv, *members, "--out", str(out)]) == 2
    one_line_error(capsys, needle)
    assert not out.exists() and not (tmp_path / "out.partial").exists()


def test_interrupt_names_the_folder_to_resume(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(phadapt, "monte_carlo", interrupted)
    out = tmp_path / "mc"
    assert main(["montecarlo", *MC, "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"phadapt: interrupted; resume with --resume {out}"]
    assert read_manifest(tmp_path / "mc.partial")["command"] == "montecarlo"


@pytest.mark.slow
def test_sigint_exits_130_without_a_traceback(tmp_path):
    out = tmp_path / "mc"
    args = ["--n", "64", "--t1", "20", "--chunk", "8", "--compare-n", "0", "--no-progress"]
    run = subprocess.Popen(
        [sys.executable, "-m", "phadapt", "montecarlo", "--out", str(out), *args],
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ | {"PHADAPT_CACHE_DIR": ""},
    )
    chunks = tmp_path / "mc.partial" / "chunks"
    deadline = time.monotonic() + 240
    while run.poll() is None and time.monotonic() < deadline:
        if chunks.exists() and any(chunks.rglob("*.ckpt")):
            break
        time.sleep(0.2)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == f"phadapt: interrupted; resume with --resume {out}"
    assert main(["montecarlo", "--resume", str(out), *args]) == 0
    with np.load(out / "results.npz") as data:
        assert data["ise"].shape == (64,)
    assert strict_json(out / "run.json")["complete"]


def test_ctrl_c_inside_a_garbage_collection_callback_is_not_lost():
    """JAX runs a callback at every collection; a KeyboardInterrupt raised inside it is
    "ignored" by Python, and an interrupted run went on to exit 0. The command's handler
    delivers the signal again once the callback has returned. (In a process of its own:
    the signal must reach a main thread with its default handling.)"""
    script = """
import gc, signal, time
from phadapt.cli._main import interrupts_outside_finalizers
fired = []
def interrupted_while_collecting(phase, info):
    if phase == "start" and not fired:
        fired.append(phase)
        signal.raise_signal(signal.SIGINT)  # handled at the next bytecode: in here
gc.callbacks.append(interrupted_while_collecting)
try:
    with interrupts_outside_finalizers():
        gc.collect()
        time.sleep(5.0)  # the redelivered signal ends this
    print("lost")
except KeyboardInterrupt:
    print("interrupted" if fired else "not fired")
"""
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert done.stdout.strip() == "interrupted", (done.stdout, done.stderr)
