"""Writing files so that nothing half-written is ever left behind.

Every file phadapt writes goes through `write_atomic`: the bytes go to a temporary file in
the same folder, which is flushed to disk and then renamed over the target (a rename within
one file system is atomic on POSIX and Windows), so a reader sees the old file or the new
one, never a mixture. A command's whole output folder is one unit too (`RunFolder`).
"""

import json
import math
import os
import pathlib
import re
import shutil
import socket
import tempfile
import time
import uuid
from collections.abc import Callable

#: Every temporary file `write_atomic` makes is named ``.NAME.phadapt-XXXXXXXX.tmp``: a
#: resumed run deletes those a kill left behind, and nothing else.
_TMP_INFIX = ".phadapt-"
_TMP_NAME = re.compile(r"^\..+\.phadapt-[a-z0-9_]{8}\.tmp$")


def write_atomic(path, write: Callable[[object], None], *, binary: bool = True) -> pathlib.Path:
    """Call ``write(file)`` on a temporary file beside `path`, then rename it onto `path`."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}{_TMP_INFIX}", suffix=".tmp"
    )
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path, text: str) -> pathlib.Path:
    """Write `text` to `path` atomically."""
    return write_atomic(path, lambda f: f.write(text.encode()))


def json_number(x):
    """A float for JSON, or None where it is not finite (JSON has no inf or NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_safe(obj):
    """`obj` with every non-finite float replaced by None, recursively."""
    if isinstance(obj, float):
        return json_number(obj)
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path, obj) -> pathlib.Path:
    """Write `obj` as strict JSON (non-finite floats as null), atomically."""
    return write_text(path, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def save_figure(fig, path, dpi: int = 130) -> pathlib.Path:
    """Save a matplotlib figure atomically and close it."""
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    try:
        return write_atomic(path, lambda f: fig.savefig(f, dpi=dpi, format=fmt))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


# -- run folders ------------------------------------------------------------------------

#: The manifest of a run folder: run id, command, versions, devices and its files.
MANIFEST = "run.json"
_PARTIAL = ".partial"


def package_version() -> str:
    """The version, defined once (``[project] version`` in pyproject.toml): the installed
    distribution's, or in a source checkout that is not installed, its pyproject.toml's.

    **Returns:** the version string (``"0+unknown"`` if neither is found).
    """
    import importlib.metadata
    import pathlib

    try:
        return importlib.metadata.version("phadapt")
    except importlib.metadata.PackageNotFoundError:
        pass
    pyproject = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        import tomllib

        return tomllib.loads(pyproject.read_text())["project"]["version"]
    except (OSError, KeyError, ValueError):
        return "0+unknown"


def _versions() -> dict:
    import jax

    return {
        "phadapt_version": package_version(),
        "jax_version": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
    }


def read_manifest(folder) -> dict | None:
    """The manifest of `folder`, or None where it has none (or an unreadable one)."""
    try:
        manifest = json.loads((pathlib.Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) and "run_id" in manifest else None


def check_output_location(out) -> pathlib.Path:
    """Refuse, before any computing, an output folder that cannot be written: an empty
    name, a path that is a file, or a nearest existing parent that is not writable."""
    if out is None or not str(out).strip():
        raise ValueError("The output folder is empty: give --out a folder name.")
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"The output folder {out} exists and is not a folder.")
    parent = out.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"Cannot create {out}: {parent} is not a folder.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"Cannot write into {parent} (permission denied).")
    return out


def _is_empty(folder: pathlib.Path) -> bool:
    return not folder.exists() or not any(folder.iterdir())


#: The lock of an unfinished run: which process writes ``OUT.partial`` (created with
#: ``O_EXCL``, so one process holds it at a time).
LOCK = ".phadapt.lock"


def _phadapt_temp_files(folder: pathlib.Path) -> list[pathlib.Path]:
    """The temporary files `write_atomic` left in `folder` (a write killed before its
    rename), found without following symbolic links."""
    found = []
    for root, _, names in os.walk(folder):  # os.walk follows no links by default
        found += [pathlib.Path(root) / n for n in names if _TMP_NAME.match(n)]
    return found


def _holds_only_scraps(folder: pathlib.Path) -> bool:
    """Whether `folder` holds nothing but what a run killed before its manifest leaves (its
    lock, a temporary file): a folder that phadapt created and may take on."""
    scraps = {*_phadapt_temp_files(folder), folder / LOCK}
    return all(p in scraps for p in folder.iterdir())


def _read_lock(folder: pathlib.Path) -> dict | None:
    """The lock of `folder` (run id, command, pid, host), or None: none, or unreadable."""
    try:
        lock = json.loads((folder / LOCK).read_text())
        lock["pid"], lock["host"] = int(lock["pid"]), str(lock["host"])
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return lock


def _lock_holder(folder: pathlib.Path) -> dict | None:
    """The process that holds `folder`'s lock, where it is alive (or may be: on another
    host), else None: no lock, an unreadable one, one of a process that has ended, or one
    of this very process (an earlier attempt in the same interpreter, which is over)."""
    holder = _read_lock(folder)
    if holder is None:
        return None
    pid, host = holder["pid"], holder["host"]
    if host != socket.gethostname():
        return holder
    if pid == os.getpid():
        return None
    if os.name != "posix":  # no cheap liveness test: assume alive
        return holder
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:  # alive, another user's
        pass
    return holder


def _refuse_if_locked(folder: pathlib.Path) -> None:
    holder = _lock_holder(folder)
    if holder is not None:
        raise ValueError(
            f"Run {holder.get('run_id')} (pid {holder['pid']} on {holder['host']}) is "
            f"writing {folder}; wait for it to end or stop it (if it has ended, delete "
            f"{folder / LOCK})."
        )


def _take_lock(folder: pathlib.Path, run_id: str, command: str) -> None:
    """Hold `folder`'s lock for this process, replacing a stale one; **raises**
    `ValueError` naming the run that holds it."""
    host = socket.gethostname()
    text = json.dumps({"run_id": run_id, "command": command, "pid": os.getpid(), "host": host})
    for _ in range(2):
        try:
            fd = os.open(folder / LOCK, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            _refuse_if_locked(folder)
            (folder / LOCK).unlink(missing_ok=True)  # stale: its process has ended
            continue
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return
    _refuse_if_locked(folder)
    raise ValueError(f"Another run is taking {folder}; wait for it.")


class RunFolder:
    """One command's output folder, written as one unit.

    Every file goes into ``OUT.partial`` beside ``OUT`` (created with ``os.mkdir``, so
    two runs cannot share it, and locked by the process that writes it: an O_EXCL lock
    file naming the run id, pid and host); `commit` writes the manifest ``run.json`` (run
    id, command, the `arguments` of the attempt that completed the run and those of the
    earlier attempts it resumed, versions, devices, the files and their sizes) and renames
    the folder onto ``OUT``. A reader sees the previous complete run or the new complete
    one; a run killed before `commit` leaves ``OUT.partial``, which ``resume=True``
    continues (or ``overwrite=True`` discards).

    Everything is checked before the disk is touched; **raises** `ValueError` for an output
    location that cannot be written, a symbolic link, a folder (``OUT`` or
    ``OUT.partial``) holding files that are not a phadapt run, a run of another command,
    an unfinished run that a live process is writing, a folder holding another run (unless
    `overwrite`), an unfinished run (unless `resume` or `overwrite`), or a complete run to
    resume that cannot be extended (`extend` names the files a complete run needs for
    ``resume=True`` to extend it; None: it cannot be).
    """

    def __init__(
        self,
        out,
        command: str,
        *,
        overwrite: bool = False,
        resume: bool = False,
        arguments: dict | None = None,
        extend: tuple[str, ...] | None = None,
    ):
        out = check_output_location(out)
        self.arguments = arguments
        if out.name.endswith(_PARTIAL):
            out = out.with_name(out.name[: -len(_PARTIAL)])
        self.final, self.command = out, command
        self.dir = out.with_name(out.name + _PARTIAL)
        for path in (out, self.dir):  # never followed: phadapt writes only its own folder
            if path.is_symlink():
                raise ValueError(
                    f"{path} is a symbolic link; phadapt writes only into a folder of its "
                    "own: choose another --out."
                )
        final = read_manifest(out) if out.exists() else None
        if not _is_empty(out) and final is None:
            raise ValueError(
                f"{out} holds files that are not a phadapt run; choose a new or empty folder."
            )
        staged = None
        if self.dir.exists():
            if not self.dir.is_dir():
                raise ValueError(f"{self.dir} exists and is not a folder; remove it first.")
            staged = read_manifest(self.dir)
            if staged is None and not _holds_only_scraps(self.dir):
                raise ValueError(
                    f"{self.dir} holds files that are not a phadapt run; move it away first."
                )
            _refuse_if_locked(self.dir)
        # A run killed before its manifest is named by its lock.
        earlier = (staged or _read_lock(self.dir)) if self.dir.exists() else final
        theirs = (earlier or {}).get("command", command)
        if resume and theirs != command:
            raise ValueError(
                f"{self.dir if self.dir.exists() else out} holds a run of `phadapt {theirs}`, "
                f"not of `phadapt {command}`: resume it with its own command, or choose "
                "another folder."
            )
        if resume and not self.dir.exists():
            if final is None:
                raise ValueError(
                    f"Nothing to resume in {out}: there is no unfinished run ({self.dir}) "
                    "and no complete run."
                )
            missing = [n for n in extend or () if not (out / n).exists()]
            if extend is None or missing:
                raise ValueError(
                    f"{out} holds a complete run"
                    + (f" without {', '.join(missing)}" if missing else "")
                    + ": nothing to resume (pass --overwrite instead of --resume to run it "
                    "again)."
                )
        if self.dir.exists() and not (resume or overwrite):
            what = f"run {staged['run_id']}" if staged else "run"
            raise ValueError(
                f"{self.dir} holds an unfinished {what} (interrupted); continue it with "
                "--resume, or pass --overwrite to discard it."
            )
        if final is not None and not (overwrite or resume):
            raise ValueError(
                f"{out} holds run {final['run_id']} of `phadapt {final.get('command')}`; "
                "pass --overwrite to replace it, or choose another --out."
            )
        # -- checked: from here on the disk is touched ---------------------------------
        self.resumed_complete = resume and not self.dir.exists()
        self.created = False  # whether this attempt made OUT.partial (`discard_refused`)
        self._before: dict[str, bytes | None] = {}  # what a refused resume puts back
        if self.dir.exists() and resume:  # continue the unfinished run
            self._manifest = self._new_manifest(staged, same_run=True)
            for name in (MANIFEST, LOCK):
                path = self.dir / name
                self._before[name] = path.read_bytes() if path.is_file() else None
            _take_lock(self.dir, self.run_id, command)
            for stale in _phadapt_temp_files(self.dir):  # a write killed before its rename
                stale.unlink(missing_ok=True)
            self._write_manifest(complete=False)
            return
        if self.dir.exists():  # --overwrite: discard the unfinished run, once it is ours
            _take_lock(self.dir, "discarding", command)
            shutil.rmtree(self.dir)
        self.dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(self.dir)
            self.created = True
        except FileExistsError:
            raise ValueError(f"Another run is writing {self.dir}; wait for it.") from None
        # Extending a complete run is a new run that carries the old one's history.
        self._manifest = self._new_manifest(final if self.resumed_complete else None)
        _take_lock(self.dir, self.run_id, command)
        self._write_manifest(complete=False)

    def _new_manifest(self, earlier: dict | None, same_run: bool = False) -> dict:
        """This attempt's manifest, after the attempts of `earlier` (a manifest; None: the
        first attempt), under `earlier`'s run id where `same_run`."""
        started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        attempts = []
        if earlier is not None:
            run_id = earlier["run_id"] if same_run else run_id
            attempts = [*earlier.get("earlier_attempts", ()), _attempt(earlier)]
        manifest = {"run_id": run_id, "command": self.command, "started": started}
        if self.arguments is not None:
            manifest["arguments"] = self.arguments
        if attempts:
            manifest["earlier_attempts"] = attempts
        return manifest

    def discard_refused(self) -> None:
        """Remove ``OUT.partial`` where this attempt made it and its input was then
        refused (a refusal leaves the disk as it was); an unfinished run it continued
        stays, to resume, with the manifest and lock it had."""
        if self.created and self.dir.is_dir():
            shutil.rmtree(self.dir, ignore_errors=True)  # the refusal is what is reported
            self.created = False
        # A continued run gets back the manifest and the lock it had (the stale lock of
        # the killed attempt: the folder is as it was, and this process holds nothing).
        for name, data in self._before.items():
            path = self.dir / name
            if data is None:
                path.unlink(missing_ok=True)
            else:
                write_atomic(path, lambda f, data=data: f.write(data))
        self._before = {}

    @property
    def run_id(self) -> str:
        return self._manifest["run_id"]

    def path(self, name: str) -> pathlib.Path:
        """Where the run's file `name` is written (inside the unfinished folder)."""
        return self.dir / name

    def _write_manifest(self, complete: bool, files=None) -> None:
        manifest = {**self._manifest, **_versions(), "complete": complete}
        if files is not None:
            manifest["files"] = files
        write_json(self.dir / MANIFEST, manifest)

    def commit(self) -> pathlib.Path:
        """Write the complete manifest and rename the folder onto the output folder."""
        files = {
            p.relative_to(self.dir).as_posix(): p.stat().st_size
            for p in sorted(self.dir.rglob("*"))
            if p.is_file() and p.name not in (MANIFEST, LOCK)
        }
        self._write_manifest(complete=True, files=files)
        old = self.final.with_name(f".{self.final.name}.old-{self.run_id}")
        moved = False
        if self.final.exists():
            os.rename(self.final, old)
            moved = True
        try:
            os.rename(self.dir, self.final)
        except BaseException:
            if moved:
                os.rename(old, self.final)
            raise
        # The lock goes with the folder: until the rename the unfinished run is held.
        (self.final / LOCK).unlink(missing_ok=True)
        if moved:
            shutil.rmtree(old, ignore_errors=True)
        return self.final


def _attempt(manifest: dict) -> dict:
    """One earlier attempt of a run, as its manifest recorded it."""
    return {k: manifest[k] for k in ("run_id", "started", "arguments") if k in manifest}
