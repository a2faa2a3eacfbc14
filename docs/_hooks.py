"""mkdocs hooks (``hooks:`` in mkdocs.yml): two pages made at build time.

- ``cli.md``: its ``<!-- phadapt-cli-help -->`` marker becomes the ``--help`` of
  ``phadapt`` and of each subcommand, from ``phadapt.cli.build_parser()``, so the page
  cannot drift from the parsers.
- ``benchmarks.md``: its ``<!-- benchmarks-readme -->`` marker becomes benchmarks/README.md
  (one source for the setup, the tables and how to rerun them).
- Examples: every ``notebooks/*.ipynb``, in file-name order, becomes a page
  ``examples/<name>/`` (rendered by mkdocs-jupyter, which does not execute anything). The
  executed copy in ``build/docs-notebooks/`` (``python docs/_notebooks.py``; another folder
  with ``PHADAPT_DOCS_NOTEBOOKS``) is used when it exists; otherwise the committed notebook
  (no outputs) is rendered and the log says so. ``PHADAPT_DOCS_REQUIRE_EXECUTED=1`` (CI)
  turns a missing executed copy into an error; an executed copy whose code differs from the
  committed notebook is always an error (rerun ``python docs/_notebooks.py``).
"""

import argparse
import json
import logging
import os
import pathlib
import shutil
import sys

from mkdocs.exceptions import PluginError
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

log = logging.getLogger("mkdocs.hooks.phadapt")

CLI_MARKER = "<!-- phadapt-cli-help -->"
HELP_WIDTH = "88"


def _root(config) -> pathlib.Path:
    return pathlib.Path(config.config_file_path).resolve().parent


def _notebooks(config) -> list[pathlib.Path]:
    return sorted((_root(config) / "notebooks").glob("*.ipynb"))


def _executed_dir(config) -> pathlib.Path:
    default = _root(config) / "build" / "docs-notebooks"
    return pathlib.Path(os.environ.get("PHADAPT_DOCS_NOTEBOOKS", default))


def _title(path: pathlib.Path) -> str:
    cells = json.loads(path.read_text())["cells"]
    first = "".join(cells[0]["source"]) if cells else ""
    line = first.splitlines()[0] if first else ""
    return line.lstrip("# ").strip() or path.stem


def _code(path: pathlib.Path) -> list[str]:
    cells = json.loads(path.read_text())["cells"]
    return ["".join(c["source"]) for c in cells]


# -- Examples: the nav entry and the files -------------------------------------------


def on_config(config):
    entries = [{_title(p): f"examples/{p.stem}.ipynb"} for p in _notebooks(config)]
    for i, item in enumerate(config.nav or []):
        if isinstance(item, dict) and "Examples" in item:
            config.nav[i] = {"Examples": entries}
    return config


@event_priority(100)  # before mkdocs-jupyter wraps the notebooks
def on_files(files, config):
    require = os.environ.get("PHADAPT_DOCS_REQUIRE_EXECUTED", "0") == "1"
    executed_dir = _executed_dir(config)
    staging = _root(config) / "build" / "docs-examples"
    shutil.rmtree(staging, ignore_errors=True)
    for source in _notebooks(config):
        executed = executed_dir / source.name
        if executed.exists():
            if _code(executed) != _code(source):
                raise PluginError(
                    f"{executed} was executed from an older {source.name}: rerun "
                    "`python docs/_notebooks.py`."
                )
            chosen = executed
        elif require:
            raise PluginError(
                f"No executed copy of {source.name} in {executed_dir}: run "
                "`python docs/_notebooks.py` first."
            )
        else:
            log.info("%s rendered without outputs (no executed copy).", source.name)
            chosen = source
        # mkdocs-jupyter needs a File with a real src_dir: stage the chosen copy.
        staged = staging / "examples" / source.name
        staged.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(chosen, staged)
        files.append(
            File(
                f"examples/{source.name}",
                src_dir=str(staging),
                dest_dir=config.site_dir,
                use_directory_urls=config.use_directory_urls,
            )
        )
    return files


# -- The command-line page ------------------------------------------------------------


def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def cli_reference(root: pathlib.Path) -> str:
    """Markdown: ``phadapt --help`` and each subcommand's ``--help``, from the checkout at
    `root` (as mkdocstrings documents it: ``paths: ["."]``)."""
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import phadapt.cli

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_WIDTH  # argparse wraps to the terminal width
    try:
        parser = phadapt.cli.build_parser()
        parts = ["## `phadapt`", "", "```text", parser.format_help().rstrip(), "```", ""]
        for name, sub in _subparsers(parser):
            parts += [f"## `phadapt {name}`", "", "```text", sub.format_help().rstrip()]
            parts += ["```", ""]
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(parts)


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "cli.md":
        if CLI_MARKER not in markdown:
            raise PluginError(f"cli.md lost its marker {CLI_MARKER}")
        markdown = markdown.replace(CLI_MARKER, cli_reference(_root(config)))
    if page.file.src_uri == "benchmarks.md":
        if BENCHMARKS_MARKER not in markdown:
            raise PluginError(f"benchmarks.md lost its marker {BENCHMARKS_MARKER}")
        markdown = markdown.replace(BENCHMARKS_MARKER, benchmarks_readme(config))
    return markdown


# -- The benchmarks page --------------------------------------------------------------

BENCHMARKS_MARKER = "<!-- benchmarks-readme -->"


def benchmarks_readme(config) -> str:
    """benchmarks/README.md without its title, headings one level down, links rebased."""
    text = (_root(config) / "benchmarks" / "README.md").read_text()
    lines = text.splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    out, fenced = [], False
    for line in lines:
        if line.startswith("```"):
            fenced = not fenced
        if not fenced and line.startswith("#"):
            line = "#" + line
        out.append(line.replace("](../docs/", "]("))
    return "\n".join(out)
