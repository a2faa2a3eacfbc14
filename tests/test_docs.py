"""The documentation site (mkdocs.yml, docs/) and the library etiquette it promises.

- Every public name (``phadapt.__all__`` and the public namespaces' ``__all__``) has an
  entry (``::: name``) in the API reference, docs/api/*.md.
- Every public function and class has a docstring in the one style (diffrax's):
  ``**Main arguments:**`` or ``**Arguments:**``, ``**Returns:**``, and ``**Raises:**``
  where the function itself raises.
- The code blocks of the Getting started page (docs/index.md) run, and say what it says.
- The command-line page is generated from the parsers; the benchmarks page from
  benchmarks/README.md.
- ``py.typed`` ships, the version is read from the package metadata, and float64 can be
  turned off (``PHADAPT_ENABLE_X64=0``), with `simulate` warning about its certificates.

``mkdocs build --strict`` itself runs in .ci/run, after the tests.
"""

import enum
import importlib
import importlib.util
import inspect
import os
import pathlib
import re
import subprocess
import sys
import textwrap
import tomllib

import pytest

import phadapt

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
NAMESPACES = ("phadapt", "phadapt.plot", "phadapt.paper", "phadapt.cli", "phadapt.robots")


def _resolve(path: str):
    module, _, name = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except ModuleNotFoundError:
        return getattr(_resolve(module), name)


def _reference_entries() -> dict[str, object]:
    entries = {}
    for page in sorted((DOCS / "api").glob("*.md")):
        for path in re.findall(r"^::: (\S+)\s*$", page.read_text(), flags=re.M):
            entries[path] = _resolve(path)
    return entries


def _public():
    """``(qualified name, object)`` of every public name that is not a module."""
    for ns in NAMESPACES:
        module = importlib.import_module(ns)
        for name in module.__all__:
            obj = getattr(module, name)
            if not inspect.ismodule(obj):
                yield f"{ns}.{name}", obj


def _unique_callables():
    seen = {}
    for path, obj in _public():
        if (inspect.isclass(obj) or inspect.isfunction(obj)) and id(obj) not in seen:
            seen[id(obj)] = (path, obj)
    return list(seen.values())


# -- the API reference ---------------------------------------------------------------


def test_every_public_name_is_in_the_reference():
    documented = _reference_entries()
    by_id = {id(obj) for obj in documented.values()}
    missing = [
        path for path, obj in _public() if path not in documented and id(obj) not in by_id
    ]
    assert not missing, f"add `::: name` entries to docs/api/*.md for {missing}"
    assert len(documented) >= 100  # 116 public names, 106 distinct objects


def test_namespaces_have_reference_pages():
    pages = "\n".join(p.read_text() for p in (DOCS / "api").glob("*.md"))
    for ns in NAMESPACES[1:]:
        assert f"::: {ns}." in pages, ns


def _has_parameters(obj) -> bool:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return False
    return any(
        p.kind not in (p.VAR_POSITIONAL,) and p.name not in ("self",)
        for p in sig.parameters.values()
    )


@pytest.mark.parametrize(
    "path,obj", _unique_callables(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_docstring_style(path, obj):
    doc = obj.__dict__.get("__doc__") if inspect.isclass(obj) else obj.__doc__
    assert doc and doc.strip(), f"{path} has no docstring"
    # One style: section headers end with a colon and open a paragraph or a list.
    assert not re.search(r"\*\*(Returns|Raises|Arguments)\*\* ", doc), (
        f"{path}: write `**Returns:**`, `**Raises:**`, `**Arguments:**` (with the colon)"
    )
    has_args = "**Arguments:**" in doc or "**Main arguments:**" in doc
    if inspect.isclass(obj):
        if _has_parameters(obj) and not issubclass(obj, (BaseException, enum.Enum)):
            assert has_args or "**Fields:**" in doc, f"{path}: document its arguments"
        return
    if _has_parameters(obj):
        assert has_args, f"{path}: add a `**Main arguments:**` (or `**Arguments:**`) section"
    assert "**Returns:**" in doc, f"{path}: add a `**Returns:**` section"
    source = textwrap.dedent(inspect.getsource(obj))
    body = source.split('"""', 2)[-1]  # after the docstring
    if re.search(r"^\s+raise \w", body, flags=re.M):
        assert "**Raises:**" in doc, f"{path} raises: add a `**Raises:**` section"


# -- pages ---------------------------------------------------------------------------


def _python_blocks(page: pathlib.Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.M | re.S)


def test_getting_started_code_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the figure block writes errors.png
    monkeypatch.setenv("MPLBACKEND", "agg")
    blocks = _python_blocks(DOCS / "index.md")
    assert len(blocks) >= 2
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(DOCS / "index.md"), "exec"), namespace)
    sol = namespace["sol"]
    # What the page says the pendulum prints.
    assert abs(float(sol.qbar[-1, 0])) < 1e-4
    assert abs(float(sol.estimates[-1, 0]) - 1.0) < 1e-3
    assert abs(float(sol.estimates[-1, 1]) - 0.3) < 1e-3
    assert float(abs(sol.energy_residual).max()) < 1e-10
    assert (tmp_path / "errors.png").exists()
    assert "energy balance residual (38)" in capsys.readouterr().out


def _hooks():
    pytest.importorskip("mkdocs")
    spec = importlib.util.spec_from_file_location("phadapt_docs_hooks", DOCS / "_hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_page_is_generated_from_the_parsers():
    hooks = _hooks()
    assert hooks.CLI_MARKER in (DOCS / "cli.md").read_text()
    text = hooks.cli_reference(ROOT)
    parser = phadapt.cli.build_parser()
    subcommands = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    names = list(subcommands[0].choices)
    assert {"reproduce", "tune", "montecarlo", "compare"} <= set(names)
    for name in names:
        assert f"## `phadapt {name}`" in text
        assert f"usage: phadapt {name}" in text


def test_benchmarks_page_includes_the_benchmarks_readme():
    hooks = _hooks()

    class Config:
        config_file_path = str(ROOT / "mkdocs.yml")

    assert hooks.BENCHMARKS_MARKER in (DOCS / "benchmarks.md").read_text()
    text = hooks.benchmarks_readme(Config())
    assert "python benchmarks/run.py" in text
    assert "../docs/" not in text


def test_every_page_is_in_the_nav():
    yml = (ROOT / "mkdocs.yml").read_text()
    for page in DOCS.rglob("*.md"):
        rel = page.relative_to(DOCS).as_posix()
        if not page.name.startswith("_"):
            assert f": {rel}" in yml, f"{rel} is not in the nav of mkdocs.yml"


# -- library etiquette ---------------------------------------------------------------


def test_py_typed_ships():
    assert (ROOT / "phadapt" / "py.typed").exists()
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "py.typed" in pyproject["tool"]["setuptools"]["package-data"]["phadapt"]


def test_version_is_defined_once():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert phadapt.__version__ == pyproject["project"]["version"]
    assert "__version__ =" not in (ROOT / "phadapt" / "__init__.py").read_text().replace(
        "__version__ = _package_version()", ""
    )


def test_float64_can_be_turned_off_and_simulate_warns():
    script = textwrap.dedent(
        """
        import warnings
        import jax
        import phadapt
        assert not jax.config.jax_enable_x64
        system = phadapt.pendulum()
        gains = phadapt.Gains.diagonal(kp=[5.0], kd=[2.0], ka=[2.0, 2.0])
        controller = phadapt.AdaptivePH(system, phadapt.Sinusoid([0.5], [1.3]), gains)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            phadapt.simulate(system, controller, q0=[0.3], t1=0.5, num_save=3)
        messages = [str(w.message) for w in caught]
        assert any("jax_enable_x64 is off" in m for m in messages), messages
        print("ok")
        """
    )
    env = {**os.environ, "PHADAPT_ENABLE_X64": "0"}
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]


def test_float64_is_on_by_default():
    out = subprocess.run(
        [sys.executable, "-c", "import jax, phadapt; print(jax.config.jax_enable_x64)"],
        env={k: v for k, v in os.environ.items() if k != "PHADAPT_ENABLE_X64"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.stdout.strip() == "True", out.stderr[-3000:]
