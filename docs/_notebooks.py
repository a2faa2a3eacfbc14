"""Execute the notebooks at full size into docs/examples/, the copies the site renders.

    python docs/_notebooks.py            # the missing or stale copies
    python docs/_notebooks.py --all      # every copy
    python docs/_notebooks.py 07_panda_payload  # only these (file stems)
    python docs/_notebooks.py --check    # list the missing or stale copies; execute nothing

``notebooks/NAME.ipynb`` stays without outputs; ``docs/examples/NAME.ipynb`` is its
executed copy, committed, with the SHA-256 of the source's code and markdown cells in its
metadata (``metadata.phadapt.source_sha256``). A copy is stale when that hash no longer
matches its source: ``mkdocs build`` (docs/_hooks.py) and tests/test_docs.py then fail
and name this command. The copies keep what a reader needs and nothing that changes from
one run or machine to the next: no execution timestamps, no progress bars (their rates),
no absolute paths.
"""

import argparse
import hashlib
import json
import os
import pathlib
import re
import sys
import sysconfig
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCES = ROOT / "notebooks"
EXECUTED = ROOT / "docs" / "examples"
REFRESH_COMMAND = "python docs/_notebooks.py"
#: Per cell, generous: at full size the tuning cells are slow on a small machine.
CELL_TIMEOUT_S = 1800

# A tqdm bar as the kernel streams it: "\rdesc:  25%|██▌  | 1/4 [00:06<00:18, 1.6it/s]".
_PROGRESS = re.compile(r"^[^\n]*\d+%\|[^\n]*\|[^\n]*\]\s*$")
# tqdm.auto's notice that ipywidgets is missing (then a plain-text bar is used).
_NO_WIDGETS = "TqdmWarning: IProgress not found"


def _cell_source(cell) -> str:
    source = cell["source"]
    return source if isinstance(source, str) else "".join(source)


def source_sha256(notebook: dict) -> str:
    """The SHA-256 of `notebook`'s code and markdown cells (their kinds and sources; not
    outputs, execution counts, metadata or cell ids, which change on save)."""
    cells = [
        [cell["cell_type"], _cell_source(cell)]
        for cell in notebook["cells"]
        if cell["cell_type"] in ("code", "markdown")
    ]
    text = json.dumps(cells, ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def sources() -> list[pathlib.Path]:
    return sorted(SOURCES.glob("*.ipynb"))


def problems() -> dict[str, str]:
    """``{notebook stem: why its executed copy cannot be shown}`` for every missing or stale
    copy, and every copy whose source is gone; empty when all are fresh."""
    found = {}
    for source in sources():
        copy = EXECUTED / source.name
        if not copy.exists():
            found[source.stem] = f"no executed copy {copy.relative_to(ROOT)}"
            continue
        executed = json.loads(copy.read_text())
        recorded = executed.get("metadata", {}).get("phadapt", {}).get("source_sha256")
        if recorded != source_sha256(json.loads(source.read_text())):
            found[source.stem] = f"{copy.relative_to(ROOT)} was executed from an older source"
        elif source_sha256(executed) != recorded:
            found[source.stem] = f"{copy.relative_to(ROOT)} was edited by hand"
    names = {source.name for source in sources()}
    for copy in sorted(EXECUTED.glob("*.ipynb")):
        if copy.name not in names:
            found[copy.stem] = f"{copy.relative_to(ROOT)} has no source in notebooks/"
    return found


def _clean_outputs(outputs: list, replacements: list[tuple[str, str]]) -> list:
    kept = []
    for output in outputs:
        if output.get("output_type") == "stream":
            text = _cell_source({"source": output["text"]})
            pieces = [p for p in re.split(r"[\r\n]", text) if p.strip()]
            if output.get("name") == "stderr" and (
                _NO_WIDGETS in text or all(_PROGRESS.match(p) for p in pieces)
            ):
                continue
            output["text"] = _replace_all(text, replacements)
        elif output.get("output_type") == "error":
            output["traceback"] = [
                _replace_all(line, replacements) for line in output["traceback"]
            ]
        kept.append(output)
    return kept


def _replace_all(text: str, replacements: list[tuple[str, str]]) -> str:
    for old, new in replacements:
        text = text.replace(old, new)
    return text


def _clean(notebook, source: pathlib.Path, cwd: str) -> None:
    """Drop what differs between runs and machines; record the source's hash."""
    # Longest first: the virtual environment lies inside the checkout.
    paths = {
        sysconfig.get_paths()["purelib"]: "site-packages",
        sysconfig.get_paths()["stdlib"]: "python",
        str(ROOT): ".",
        cwd: ".",
        os.path.realpath(cwd): ".",
    }
    replacements = sorted(paths.items(), key=lambda item: -len(item[0]))
    for cell in notebook.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type == "code":
            cell.outputs = _clean_outputs(cell.outputs, replacements)
    notebook.metadata.get("language_info", {}).pop("version", None)
    notebook.metadata["phadapt"] = {
        "source": source.relative_to(ROOT).as_posix(),
        "source_sha256": source_sha256(json.loads(source.read_text())),
        "sizes": "full",
    }


def execute(source: pathlib.Path) -> pathlib.Path:
    """Execute `source` at full size into docs/examples/ (written atomically)."""
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(source, as_version=4)
    with tempfile.TemporaryDirectory() as cwd:  # files the notebook writes go here
        NotebookClient(
            notebook,
            timeout=CELL_TIMEOUT_S,
            kernel_name="python3",
            record_timing=False,
            resources={"metadata": {"path": cwd}},
        ).execute()
        _clean(notebook, source, cwd)
    target = EXECUTED / source.name
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        nbformat.write(notebook, tmp)
        tmp.replace(target)
    finally:
        tmp.unlink(missing_ok=True)
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--all", action="store_true", help="every copy, fresh or not")
    parser.add_argument("--check", action="store_true", help="only list the stale copies")
    parser.add_argument("names", nargs="*", help="only these notebooks (file stems)")
    args = parser.parse_args(argv)

    stale = problems()
    if args.check:
        for name, why in stale.items():
            print(f"{name}: {why}")
        return 1 if stale else 0
    chosen = [
        source
        for source in sources()
        if (source.stem in args.names if args.names else args.all or source.stem in stale)
    ]
    unknown = set(args.names) - {source.stem for source in sources()}
    if unknown:
        parser.error(f"no notebooks/{sorted(unknown)[0]}.ipynb")
    # The notebooks' full sizes, figures inline (as in Jupyter), this checkout's phadapt.
    os.environ.pop("PHADAPT_NOTEBOOK_SMALL", None)
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
    )
    for source in chosen:
        start = time.perf_counter()
        target = execute(source)
        elapsed = time.perf_counter() - start
        print(f"{source.stem}: {elapsed:.1f} s -> {target.relative_to(ROOT)}", flush=True)
    if not chosen:
        print("every executed copy is fresh")
    return 0


if __name__ == "__main__":
    sys.exit(main())
