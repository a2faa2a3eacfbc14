"""Execute every notebooks/*.ipynb into build/docs-notebooks/ for the documentation site.

    python docs/_notebooks.py [--out DIR] [--full]

Small sizes (``PHADAPT_NOTEBOOK_SMALL=1``) unless ``--full``; the committed notebooks stay
without outputs. ``mkdocs build`` (docs/_hooks.py) renders these executed copies. About
2-3 minutes on two CPU cores.
"""

import argparse
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "build" / "docs-notebooks")
    parser.add_argument("--full", action="store_true", help="the notebooks' full sizes")
    parser.add_argument("names", nargs="*", help="only these notebooks (file stems)")
    args = parser.parse_args(argv)

    import nbformat
    from nbclient import NotebookClient

    if not args.full:
        os.environ["PHADAPT_NOTEBOOK_SMALL"] = "1"
    os.environ.setdefault("MPLBACKEND", "agg")
    # The kernels import this checkout's phadapt, as the tests' kernels do.
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
    )
    args.out.mkdir(parents=True, exist_ok=True)
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        if args.names and path.stem not in args.names:
            continue
        start = time.perf_counter()
        notebook = nbformat.read(path, as_version=4)
        with tempfile.TemporaryDirectory() as cwd:  # files the notebook writes go here
            NotebookClient(
                notebook,
                timeout=900,
                kernel_name="python3",
                resources={"metadata": {"path": cwd}},
            ).execute()
        target = args.out / path.name
        tmp = target.with_suffix(".ipynb.tmp")
        nbformat.write(notebook, tmp)
        tmp.replace(target)
        print(f"{path.stem}: {time.perf_counter() - start:.1f} s -> {target}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
