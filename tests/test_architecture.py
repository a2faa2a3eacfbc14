"""The folders are the architecture: data flows one way, from systems up to the CLI.

Every import inside ``phadapt/`` is read from the source (module level and inside
functions) and checked against the layer order below; module-level imports must also be
free of cycles.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "phadapt"

#: Lower layers first; a module may import its own package and any layer before its own.
LAYERS = [
    {"_custom_types", "_checks", "_compat", "_io", "_tracing"},
    {"_compile", "_devices"},
    {"_config"},
    {"_systems"},
    {"_controllers", "_robots"},
    {"_sim"},
    {"_analysis", "_batch"},
    {"_tuning"},
    {"_cases"},
    {"plot", "robots"},
    {"paper"},
    {"cli"},
]


def _layer(package: str) -> int:
    for i, names in enumerate(LAYERS):
        if package in names:
            return i
    raise AssertionError(f"phadapt/{package} is in no layer of tests/test_architecture.py")


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: pathlib.Path):
    """``(target module, at module level)`` for every import of a phadapt module."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text())
    top_level = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("phadapt"):
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    full = (
                        sub
                        if (ROOT.parent / sub.replace(".", "/")).exists()
                        or (ROOT.parent / (sub.replace(".", "/") + ".py")).exists()
                        else target
                    )
                    yield full, id(node) in top_level
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("phadapt"):
                    yield alias.name, id(node) in top_level


def _package_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


MODULES = sorted(ROOT.rglob("*.py"))


def test_every_module_is_in_a_layer():
    for path in MODULES:
        package = _package_of(_module_name(path))
        if package is not None and package != "__main__":
            _layer(package)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_import_from_a_higher_layer(path):
    source = _package_of(_module_name(path))
    if source in (None, "__main__"):
        return  # phadapt/__init__.py re-exports everything
    for target, _ in _imports(path):
        package = _package_of(target)
        if package is None:
            # `from .. import X` (the top level): only the command line may, lazily.
            assert source == "cli", f"{path.relative_to(ROOT)} imports phadapt's top level"
            continue
        if package == source:
            continue
        assert _layer(package) < _layer(source), (
            f"{path.relative_to(ROOT)} ({source}) imports {target} ({package}): "
            "a lower layer must not import a higher one"
        )


def _import_graph() -> dict[str, set[str]]:
    graph = {_module_name(p): set() for p in MODULES}
    for path in MODULES:
        for target, top_level in _imports(path):
            if top_level and target in graph and target != _module_name(path):
                graph[_module_name(path)].add(target)
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(node):
        state[node] = "active"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "active":
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_import_cycles():
    cycle = _find_cycle(_import_graph())
    assert cycle is None, f"import cycle: {' -> '.join(cycle)}"


def test_the_checks_can_fail():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _layer("cli") > _layer("_batch") > _layer("_sim") > _layer("_systems")


def test_importing_phadapt_does_not_import_matplotlib():
    """Every command and script imports phadapt; matplotlib loads only when drawing."""
    import subprocess
    import sys

    script = (
        "import sys, phadapt, phadapt.plot, phadapt.paper; print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


#: Modules allowed over `MAX_MODULE_LINES` for now, each with why; split them and empty it.
LONG_MODULES = {}
MAX_MODULE_LINES = 500


def _long_modules(root: pathlib.Path, limit: int) -> dict[str, int]:
    lengths = {
        str(p.relative_to(root)): len(p.read_text().splitlines()) for p in root.rglob("*.py")
    }
    return {path: n for path, n in lengths.items() if n > limit}


def test_modules_stay_short():
    """One concept per module: none over `MAX_MODULE_LINES` lines but the listed ones,
    and the list names only modules that are still long."""
    long = _long_modules(ROOT, MAX_MODULE_LINES)
    assert set(long) <= set(LONG_MODULES), (
        f"over {MAX_MODULE_LINES} lines: {sorted(set(long) - set(LONG_MODULES))}; split them"
    )
    stale = [path for path in LONG_MODULES if path not in long]
    assert not stale, f"{stale} are short now (or gone): remove them from LONG_MODULES"


def test_the_length_check_can_fail(tmp_path):
    (tmp_path / "short.py").write_text("x = 1\n" * 3)
    (tmp_path / "long.py").write_text("x = 1\n" * 4)
    assert _long_modules(tmp_path, 3) == {"long.py": 4}


def _source_nodes():
    for path in MODULES:
        yield path, ast.walk(ast.parse(path.read_text()))


def _uses_thread_local(nodes) -> bool:
    """Whether the AST nodes use ``threading.local`` (as an attribute or imported)."""
    for node in nodes:
        if isinstance(node, ast.Attribute) and node.attr == "local":
            if isinstance(node.value, ast.Name) and node.value.id == "threading":
                return True
        if isinstance(node, ast.ImportFrom) and node.module == "threading":
            if any(alias.name == "local" for alias in node.names):
                return True
    return False


def test_no_thread_local_state():
    """No ``threading.local`` anywhere in phadapt: what a thread set must never change
    what another call traces (execution choices are arguments, e.g. `OwnSteps`)."""
    found = [
        str(path.relative_to(ROOT))
        for path, nodes in _source_nodes()
        if _uses_thread_local(nodes)
    ]
    assert not found, f"threading.local in {sorted(found)}"
    # The check can fail: both spellings are found, a lock is not.
    assert _uses_thread_local(ast.walk(ast.parse("import threading\ns = threading.local()")))
    assert _uses_thread_local(ast.walk(ast.parse("from threading import local")))
    assert not _uses_thread_local(ast.walk(ast.parse("import threading\nk = threading.Lock()")))


def _private_import(node) -> str | None:
    """The private JAX or equinox module `node` imports (``jax._src``, ``equinox._x``),
    or None."""
    names = []
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
        names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
    for name in names:
        parts = name.split(".")
        if parts[0] in ("jax", "equinox") and any(p.startswith("_") for p in parts[1:]):
            return name
    return None


def test_private_jax_and_equinox_only_in_compat():
    """Only phadapt/_compat.py imports ``jax._src`` or a private equinox module, so that a
    new release breaks one module (tests/test_compat.py names what it uses)."""
    found = []
    for path, nodes in _source_nodes():
        if path == ROOT / "_compat.py":
            continue
        found += [
            f"{path.relative_to(ROOT)}: {name}"
            for node in nodes
            if (name := _private_import(node)) is not None
        ]
    assert not found, found
    assert _private_import(ast.parse("from jax._src import core").body[0]) == "jax._src"
    assert _private_import(ast.parse("import equinox._errors").body[0]) == "equinox._errors"
    assert _private_import(ast.parse("from jax import lax").body[0]) is None


NAMESPACES = ("phadapt", "phadapt.robots", "phadapt.plot", "phadapt.paper", "phadapt.cli")


def _public_names(module) -> dict[str, object]:
    """The public names of a namespace: its ``__all__`` and every attribute not named
    privately, modules (the namespaces themselves) aside."""
    import inspect

    names = {n for n in dir(module) if not n.startswith("_")} | set(module.__all__)
    return {
        n: getattr(module, n, None)
        for n in names
        if not inspect.ismodule(getattr(module, n, None))
    }


def _one_home_problems(namespaces: dict) -> list[str]:
    """Every way `namespaces` (``{qualified name: module}``) break "one home per name": a
    name in two ``__all__``s, an ``__all__`` entry the module lacks, or one name for two
    different objects in two namespaces."""
    problems, homes = [], {}
    for ns, module in namespaces.items():
        for name in module.__all__:
            if not hasattr(module, name):
                problems.append(f"{ns}.__all__ lists {name!r}, which {ns} lacks")
            homes.setdefault(name, []).append(ns)
    problems += [
        f"{name!r} is exported from {' and '.join(where)}"
        for name, where in sorted(homes.items())
        if len(where) > 1
    ]
    seen = {}
    for ns, module in namespaces.items():
        for name, obj in sorted(_public_names(module).items()):
            for other_ns, other in seen.get(name, []):
                if other is not obj:
                    problems.append(f"{ns}.{name} and {other_ns}.{name} are different objects")
            seen.setdefault(name, []).append((ns, obj))
    return problems


def test_every_public_name_has_one_home():
    """Robot names live in phadapt.robots, figures in phadapt.plot, the paper's studies in
    phadapt.paper; a name is exported once, and one name means one object."""
    import importlib
    import types

    namespaces = {ns: importlib.import_module(ns) for ns in NAMESPACES}
    assert _one_home_problems(namespaces) == []
    # The check can fail: each kind of problem is found.
    a = types.SimpleNamespace(__all__=["f", "g", "lost"], f=len, g=abs)
    b = types.SimpleNamespace(__all__=["f"], f=len, g=min)
    found = _one_home_problems({"a": a, "b": b})
    assert "a.__all__ lists 'lost', which a lacks" in found
    assert "'f' is exported from a and b" in found
    assert "b.g and a.g are different objects" in found
    assert len(found) == 3
