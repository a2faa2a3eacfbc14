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
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable


def write_atomic(path, write: Callable[[object], None], *, binary: bool = True) -> pathlib.Path:
    """Call ``write(file)`` on a temporary file beside `path`, then rename it onto `path`."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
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


class RunFolder:
    """One command's output folder, written as one unit.

    Every file goes into ``OUT.partial`` beside ``OUT`` (created with ``os.mkdir``, so
    two runs cannot share it); `commit` writes the manifest ``run.json`` (run id,
    command and its `arguments`, versions, devices, the files and their sizes) and
    renames the folder onto
    ``OUT``. A reader sees the previous complete run or the new complete one; a run
    killed before `commit` leaves ``OUT.partial``, which ``resume=True`` continues (or
    ``overwrite=True`` discards).

    **Raises** `ValueError`, before anything is computed, for an output location that
    cannot be written, a folder holding files that are not a phadapt run, a folder
    holding another run (unless `overwrite`), or an unfinished run (unless `resume` or
    `overwrite`).
    """

    def __init__(
        self,
        out,
        command: str,
        *,
        overwrite: bool = False,
        resume: bool = False,
        arguments: dict | None = None,
    ):
        out = check_output_location(out)
        self.arguments = arguments
        if out.name.endswith(_PARTIAL):
            out = out.with_name(out.name[: -len(_PARTIAL)])
        self.final, self.command = out, command
        self.dir = out.with_name(out.name + _PARTIAL)
        self.resumed_complete = False
        final = read_manifest(out) if out.exists() else None
        if not _is_empty(out) and final is None:
            raise ValueError(
                f"{out} holds files that are not a phadapt run; choose a new or empty folder."
            )
        staged = read_manifest(self.dir) if self.dir.exists() else None
        if self.dir.exists() and resume:
            for stale in self.dir.rglob(".*.tmp"):  # a write killed before its rename
                stale.unlink()
            self._manifest = staged or self._new_manifest()
            if staged is None:
                self._write_manifest(complete=False)
            return
        if resume and final is None:
            raise ValueError(
                f"Nothing to resume in {out}: there is no unfinished run ({self.dir}) and no "
                "complete run."
            )
        if self.dir.exists():
            if not overwrite:
                what = f"run {staged['run_id']}" if staged else "run"
                raise ValueError(
                    f"{self.dir} holds an unfinished {what} (interrupted, or still running); "
                    "continue it with --resume, or pass --overwrite to discard it."
                )
            shutil.rmtree(self.dir)
        if final is not None and not (overwrite or resume):
            raise ValueError(
                f"{out} holds run {final['run_id']} of `phadapt {final.get('command')}`; "
                "pass --overwrite to replace it, or choose another --out."
            )
        self.resumed_complete = resume
        self.dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(self.dir)
        except FileExistsError:
            raise ValueError(f"Another run is writing {self.dir}; wait for it.") from None
        self._manifest = self._new_manifest()
        self._write_manifest(complete=False)

    def _new_manifest(self) -> dict:
        run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        manifest = {"run_id": run_id, "command": self.command, "started": started}
        if self.arguments is not None:
            manifest["arguments"] = self.arguments
        return manifest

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
            if p.is_file() and p.name != MANIFEST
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
        if moved:
            shutil.rmtree(old, ignore_errors=True)
        return self.final
