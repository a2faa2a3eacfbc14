"""The benchmarks as a user reads and reruns them (benchmarks/).

- benchmarks/README.md is the results page: short, and its tables are what the runner's
  report makes of the stored full run (docs/figures/benchmark_results.json).
- The scripts use phadapt's public names only (one marked exception, until
  `monte_carlo` takes a public batching object).
- The runner keeps its command line; `tuning.py`'s copies of `phadapt tune`'s robot
  defaults and start gains are still the command's.
"""

import ast
import json
import math
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import phadapt

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
README_MAX_LINES = 300

#: (script, private package) pairs allowed: none.
ALLOWED_PRIVATE: set = set()


@pytest.fixture(scope="module")
def scripts_on_path():
    sys.path.insert(0, str(BENCHMARKS))
    yield
    sys.path.remove(str(BENCHMARKS))


def _private_phadapt_names(tree: ast.AST) -> set[str]:
    """Every ``phadapt...`` module or attribute path in `tree` with a private part."""
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Attribute):
            parts, value = [node.attr], node.value
            while isinstance(value, ast.Attribute):
                parts.append(value.attr)
                value = value.value
            if isinstance(value, ast.Name):
                names = [".".join([value.id, *reversed(parts)])]
        for name in names:
            parts = name.split(".")
            private = [i for i, p in enumerate(parts) if p[:1] == "_" and p[:2] != "__"]
            if parts[0] == "phadapt" and private:
                # Up to the first private part: `phadapt._x.y` and `phadapt._x` are one.
                found.add(".".join(parts[: private[0] + 1]))
    return found


def test_the_check_finds_private_names():
    code = (
        "import phadapt\nfrom phadapt._io import write_text\nimport phadapt.cli._tune\n"
        "x = phadapt._tuning.start_parameters\nfrom phadapt.robots import from_com\n"
        "y = phadapt.monte_carlo, phadapt.__version__\n"
    )
    found = _private_phadapt_names(ast.parse(code))
    assert found == {"phadapt._io", "phadapt.cli._tune", "phadapt._tuning"}


def test_benchmarks_use_public_names_only():
    found = set()
    for path in sorted(BENCHMARKS.glob("*.py")):
        tree = ast.parse(path.read_text())
        found |= {(path.name, name) for name in _private_phadapt_names(tree)}
    assert found <= ALLOWED_PRIVATE, sorted(found - ALLOWED_PRIVATE)


def test_benchmarks_readme_is_a_short_results_page():
    lines = (BENCHMARKS / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"{len(lines)} lines; the history goes to NOTES.md"
    text = "\n".join(lines)
    assert "python benchmarks/run.py" in text
    assert (BENCHMARKS / "NOTES.md").exists()


def test_readme_tables_are_the_report_of_the_stored_run(scripts_on_path):
    """The runner's report, applied to the full run kept in docs/figures, gives every
    line of the README's main tables (so the split runner still writes them)."""
    import _report

    results = _report.load_results(ROOT / "docs" / "figures" / "benchmark_results.json")
    lines = [line for line in _report.markdown(results).splitlines() if line.strip()]
    readme = (BENCHMARKS / "README.md").read_text().splitlines()
    assert len(lines) > 40
    assert [line for line in lines if line not in readme] == []
    assert (
        "| phadapt `monte_carlo`, every default (per-member, 401 saves) | 1024 | 270 us | 0.92x | 1028x |"
        in lines
    )


def test_runner_keeps_its_command_line():
    out = subprocess.run(
        [sys.executable, str(BENCHMARKS / "run.py"), "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for flag in ("--quick", "--out", "--sizes", "--only-main", "--no-variants", "--sampled"):
        assert flag in out
    assert "--only {panda}" in out and "--panda N T1 SCIPY_N" in out


def test_runner_parses_its_hidden_flags(scripts_on_path):
    import run

    args = run.build_parser().parse_args(
        ["--chain-row", "8", "64", "--chunk", "512", "--t1", "4", "--paper-ka"]
    )
    assert (args.chain_row, args.chunk, args.t1, args.paper_ka) == ([8, 64], 512, 4.0, True)
    assert run.build_parser().parse_args([]).panda == (256, 40.0, 2)


def test_json_writes_are_atomic_and_strict_when_asked(tmp_path, scripts_on_path):
    import _common

    path = tmp_path / "r.json"
    _common.write_json(path, {"a": float("nan"), "b": [1.5, math.inf]}, strict=True)
    assert json.loads(path.read_text()) == {"a": None, "b": [1.5, None]}
    _common.write_json(path, {"n": np.int64(3)})
    assert json.loads(path.read_text()) == {"n": "3"}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_tuning_copies_are_the_commands(scripts_on_path):
    import tuning

    from phadapt._tuning import start_parameters
    from phadapt.cli import _tune

    assert tuning.ROBOT_TUNE_DEFAULTS == _tune.DEFAULTS["robot"]
    assert tuning.PAYLOAD_RANGE == _tune.PAYLOAD_RANGE
    assert tuning.ROBOT_CONTROL_WEIGHT == _tune.ROBOT_CONTROL_WEIGHT
    case = phadapt.case("planar_2r")
    controller = phadapt.AdaptivePH(case.system, case.trajectory, case.gains)
    for parameterization in ("log", "cholesky", "natural"):
        mine = tuning.start_parameters(case.system, controller, parameterization)
        theirs = start_parameters(case.system, controller, parameterization)
        assert type(mine) is type(theirs)
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(theirs), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
