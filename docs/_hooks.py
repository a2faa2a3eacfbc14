"""mkdocs hooks (``hooks:`` in mkdocs.yml): pages made at build time, and a site that
reads offline.

- ``cli.md``: its ``<!-- phadapt-cli-help -->`` marker becomes the ``--help`` of
  ``phadapt`` and of each subcommand, from ``phadapt.cli.build_parser()``, so the page
  cannot drift from the parsers.
- ``benchmarks.md``: its ``<!-- benchmarks-readme -->`` marker becomes benchmarks/README.md
  (one source for the setup, the tables and how to rerun them).
- Examples: every ``notebooks/*.ipynb``, in file-name order, becomes a page
  ``examples/<name>/``, rendered by mkdocs-jupyter (which executes nothing) from its
  committed full-size executed copy ``docs/examples/<name>.ipynb``. A missing or stale copy
  (its source changed since it ran) is an error naming the command that refreshes it,
  ``python docs/_notebooks.py``.
- Offline: MathJax, which the notebook pages load, is copied into the site from the
  ``jupyter-server-mathjax`` package (``assets/mathjax/``; mkdocs.yml points
  mkdocs-jupyter's ``custom_mathjax_url`` there), the notebook pages lose nbconvert's
  loader of mermaid.js (the notebooks draw no mermaid diagrams), and a page that would
  still load a script, a style sheet or a font from another host is an error.
"""

import argparse
import importlib.util
import json
import os
import pathlib
import re
import shutil
import sys

from mkdocs.exceptions import PluginError

CLI_MARKER = "<!-- phadapt-cli-help -->"
HELP_WIDTH = "88"
#: Where in the site the hook puts MathJax (mkdocs.yml's ``custom_mathjax_url`` loads it).
MATHJAX_DIR = "assets/mathjax"
#: A MathJax configuration written beside it (``config=...,local/phadapt`` in the URL): the
#: package ships the STIX-Web fonts only, not MathJax's default TeX web fonts.
MATHJAX_LOCAL_CONFIG = "config/local/phadapt.js"
_MATHJAX_FONTS = """MathJax.Hub.Config({"HTML-CSS": {availableFonts: [], webFont: "STIX-Web", imageFont: null}});
MathJax.Ajax.loadComplete("[MathJax]/config/local/phadapt.js");
"""


def _root(config) -> pathlib.Path:
    return pathlib.Path(config.config_file_path).resolve().parent


def executed_notebooks():
    """docs/_notebooks.py as a module: the executed copies and their freshness."""
    path = pathlib.Path(__file__).resolve().parent / "_notebooks.py"
    spec = importlib.util.spec_from_file_location("phadapt_docs_notebooks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _title(path: pathlib.Path) -> str:
    cells = json.loads(path.read_text())["cells"]
    first = "".join(cells[0]["source"]) if cells else ""
    line = first.splitlines()[0] if first else ""
    return line.lstrip("# ").strip() or path.stem


# -- Examples: the nav entry and the executed copies ---------------------------------


def on_config(config):
    notebooks = executed_notebooks()
    entries = [{_title(p): f"examples/{p.stem}.ipynb"} for p in notebooks.sources()]
    for i, item in enumerate(config.nav or []):
        if isinstance(item, dict) and "Examples" in item:
            config.nav[i] = {"Examples": entries}
    return config


def on_pre_build(config):
    notebooks = executed_notebooks()
    problems = notebooks.problems()
    if problems:
        listed = "; ".join(f"{name}: {why}" for name, why in problems.items())
        raise PluginError(
            f"The Examples pages render docs/examples/*.ipynb: {listed}. Refresh them with "
            f"`{notebooks.REFRESH_COMMAND}` (the stale ones) and commit them."
        )


# -- Offline: MathJax from a package, no asset from another host ---------------------


def mathjax_source() -> pathlib.Path:
    """The MathJax 2 files that the ``jupyter-server-mathjax`` package ships (the version
    nbconvert's template configures)."""
    try:
        import jupyter_server_mathjax
    except ImportError as err:
        raise PluginError(
            "The notebook pages load MathJax from the site: pip install '.[docs]' "
            "(jupyter-server-mathjax)."
        ) from err
    return pathlib.Path(jupyter_server_mathjax.__file__).parent / "static"


# Where a page names something the browser fetches: <script src>, <link href>, import(),
# @import and url() of inline styles; protocol-relative ("//host/x.js") included.
_REMOTE = r"""((?:https?:)?//[^"'\s)>]+)"""
_ASSET_PATTERNS = [
    re.compile(r"<script\b[^>]*?\bsrc\s*=\s*[\"']?" + _REMOTE, re.I),
    re.compile(r"<link\b[^>]*?\bhref\s*=\s*[\"']?" + _REMOTE, re.I),
    re.compile(r"\bimport\s*\(\s*[\"']" + _REMOTE),
    re.compile(r"@import\s+(?:url\(\s*)?[\"']?" + _REMOTE, re.I),
    re.compile(r"\burl\(\s*[\"']?" + _REMOTE, re.I),
]
# nbconvert's loader of mermaid.js: an inline module script that imports it from a CDN
# when the page has a mermaid diagram.
_MERMAID_LOADER = re.compile(
    r"<script type=\"module\">(?:(?!</script>).)*?jp-Mermaid(?:(?!</script>).)*?</script>",
    re.S,
)


def remote_assets(html: str) -> list[str]:
    """The URLs of the scripts, style sheets, fonts and images that `html` would load
    from another host."""
    return [url for pattern in _ASSET_PATTERNS for url in pattern.findall(html)]


def without_mermaid_loader(html: str) -> str:
    """`html` without nbconvert's mermaid.js loader; an error if it has a diagram."""
    stripped = _MERMAID_LOADER.sub("", html)
    if 'class="jp-Mermaid' in stripped:
        raise PluginError("A notebook draws a mermaid diagram: mermaid.js is not served.")
    return stripped


def on_post_page(output, page, config):
    if page.file.src_uri.endswith(".ipynb"):
        output = without_mermaid_loader(output)
    remote = remote_assets(output)
    if remote:
        raise PluginError(f"{page.file.src_uri} loads {remote[0]} from another host.")
    return output


def on_post_build(config):
    target = pathlib.Path(config.site_dir) / MATHJAX_DIR
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(mathjax_source(), target)
    (target / MATHJAX_LOCAL_CONFIG).parent.mkdir(parents=True, exist_ok=True)
    (target / MATHJAX_LOCAL_CONFIG).write_text(_MATHJAX_FONTS)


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
