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


@pytest.mark.slow  # two small Monte Carlos of each case, compiled twice (two device sets)
def test_gpu_check_runs_on_the_cpu_at_tiny_sizes(tmp_path):
    """The GPU command, until a GPU is lent: refused in one line without an accelerator,
    and with ``--allow-cpu`` its rows (2R at two sizes, the Panda), each beside the
    host's CPU up to ``--cpu-max`` members, the table and the environment."""
    command = [
        sys.executable,
        str(BENCHMARKS / "run.py"),
        "--gpu-check",
        "--out",
        str(tmp_path),
    ]
    if not any(d.platform != "cpu" for d in jax.devices()):
        refused = subprocess.run(command, capture_output=True, text=True)
        assert refused.returncode != 0
        last = refused.stderr.strip().splitlines()[-1]
        assert last.startswith("run.py --gpu-check: No accelerator") and "--allow-cpu" in last
        assert "Traceback" not in refused.stderr
        assert not (tmp_path / "gpu_check.json").exists()
    tiny = ["--allow-cpu", "--gpu-sizes", "4", "8", "--gpu-panda", "2", "--gpu-t1", "0.5"]
    tiny += ["--cpu-max", "4", "--gpu-chunk", "4"]
    subprocess.run([*command, *tiny], capture_output=True, text=True, check=True)
    check = json.loads((tmp_path / "gpu_check.json").read_text())
    rows = {(row["case"], row["n"]): row for row in check["rows"]}
    assert set(rows) == {("planar_2r", 4), ("planar_2r", 8), ("panda", 2)}
    for (_, n), row in rows.items():
        assert row["accelerator"]["failed"] == 0 and row["accelerator"]["seconds"] > 0
        assert ("cpu" in row) == (n <= 4) and ("speedup" in row) == (n <= 4)
    assert check["goal_met"] is None  # not the goal's horizon
    assert check["environment"]["jax"] == jax.__version__
    table = (tmp_path / "gpu_check.md").read_text()
    assert table.count("| planar_2r |") == 2 and "| panda | 2 |" in table
