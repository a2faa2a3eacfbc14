"""Run folders are one unit: each file written atomically, a kill at any write leaves the
old complete run, and a command refuses a folder (or a result) it cannot stand behind."""

import os
import pathlib

import numpy as np
import pytest
from helpers import Killed, kill_at, strict_json

import phadapt
from phadapt._io import MANIFEST, RunFolder, read_manifest, write_text
from phadapt.cli import main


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


# -- every command writes through RunFolder: killed at each write, then resume or refuse ---

COMMANDS = {
    "montecarlo": ["--n", "3", "--t1", "1", "--num-save", "11", "--chunk", "2"]
    + ["--compare-n", "0", "--no-progress"],
    "reproduce": ["--t1", "1"],
    "tune": ["--steps", "2", "--batch", "1", "--heldout", "1", "--t1", "0.5"]
    + ["--no-baseline", "--no-progress"],
}
RESUMABLE = ("montecarlo", "tune")
RESULTS = {"montecarlo": "results.npz", "reproduce": "summary.json"}


def disk(folder):
    """Every path under `folder` and the bytes of its files."""
    return {
        p: p.read_bytes() if p.is_file() else None
        for p in sorted(pathlib.Path(folder).rglob("*"))
    }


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


# Every command writes through the RunFolder that test_run_folder_fault_at_every_write
# kills at each rename; what differs between commands is whether a killed run resumes
# (montecarlo, as tune) or is redone with --overwrite (reproduce, as compare).
@pytest.mark.slow
@pytest.mark.parametrize("command", ["montecarlo", "reproduce"])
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
            # A plain rerun is refused with the reason, and so is a resume by another
            # command, both leaving the disk as it was; --resume (or --overwrite) goes on.
            before = disk(tmp_path)
            assert main(args) == 2
            err = capsys.readouterr().err
            assert "unfinished run" in err or "holds run" in err
            other = "tune" if command == "montecarlo" else "montecarlo"
            assert main([other, "--resume", str(out), *COMMANDS[other]]) == 2
            assert f"not of `phadapt {other}`" in capsys.readouterr().err
            assert disk(tmp_path) == before
            if command in RESUMABLE:
                assert main([command, "--resume", str(out), *COMMANDS[command]]) == 0
                if pathlib.Path(f"{out}.partial", MANIFEST) in before:  # a recorded attempt
                    assert "earlier_attempts" in read_manifest(out)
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


def test_monte_carlo_refuses_up_front(paper, tmp_path, monkeypatch, capsys):
    def never(*args, **kwargs):
        raise AssertionError("computed before checking --out")

    monkeypatch.setattr(phadapt, "monte_carlo", never)
    (tmp_path / "file").write_text("")
    for out, match in (("", "empty"), (str(tmp_path / "file"), "not a folder")):
        assert main(["montecarlo", "--out", out, "--n", "2", "--no-progress"]) == 2
        assert match in capsys.readouterr().err
    with pytest.raises(ValueError, match="GB"):
        phadapt._batch.check_memory(paper[0], 10**12, 401)
    assert main(["montecarlo", "--out", str(tmp_path / "x"), "--n", str(10**12)]) == 2


@pytest.mark.slow
@pytest.mark.filterwarnings("error::UserWarning")  # no degenerate figure either
def test_montecarlo_all_failed_exits_non_zero(tmp_path, capsys):
    out = tmp_path / "mc"
    args = ["montecarlo", "--out", str(out), "--n", "2", "--t1", "1", "--num-save", "5"]
    assert main([*args, "--max-steps", "2", "--compare-n", "0", "--no-progress"]) == 1
    assert "all 2 members failed" in capsys.readouterr().err
    assert strict_json(out / "summary.json")["n_failed"] == 2  # written all the same
    assert (out / "envelope.png").stat().st_size > 0


@pytest.mark.slow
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
    assert main(["tune", "--resume", str(out), *fewer]) == 2
    assert "at step 2 and this run asks for steps=1" in capsys.readouterr().err
    assert not (tmp_path / "t.partial").exists()  # the refusal left the disk as it was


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
