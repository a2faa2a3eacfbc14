"""The documentation site (mkdocs.yml, docs/) and the library etiquette it promises.

- Every public name (``phadapt.__all__`` and the public namespaces' ``__all__``) has an
  entry (``::: name``) in the API reference, docs/api/*.md.
- Every public function and class has a docstring in the one style (diffrax's):
  ``**Main arguments:**`` or ``**Arguments:**``, ``**Returns:**``, and ``**Raises:**``
  where the function itself raises.
- The code blocks of every page run, and do what the page says they do (print, write,
  return); every documented ``phadapt ...`` command line parses with the real parser.
- The command-line page is generated from the parsers; the benchmarks page from
  benchmarks/README.md.
- ``py.typed`` ships, the version is read from the package metadata, and float64 can be
  turned off (``PHADAPT_ENABLE_X64=0``), with `simulate` warning about its certificates.

- The Examples pages' executed notebooks (docs/examples/) are fresh, full size and free of
  run-to-run noise; no page loads a script, style sheet or font from another host.

``mkdocs build --strict`` itself runs in .ci/run, after the tests.
"""

import argparse
import enum
import importlib
import importlib.util
import inspect
import itertools
import json
import os
import pathlib
import re
import shlex
import subprocess
import sys
import textwrap
import tomllib
import types

import jax
import numpy as np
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


@pytest.mark.slow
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


# Every other page with ```python blocks: its blocks run in order in one namespace (as
# a reader pasting them would) and do what the page says. `substitutions` are explicit
# stand-ins for what CI cannot run (each must occur exactly once on the page).
def _run_page(page: pathlib.Path, substitutions: dict[str, str]) -> list[dict]:
    """The namespace after each block of `page`."""
    blocks = _python_blocks(page)
    for old in substitutions:
        assert sum(block.count(old) for block in blocks) == 1, f"{page.name}: {old!r}"
    namespace: dict = {}
    states = []
    for block in blocks:
        for old, new in substitutions.items():
            block = block.replace(old, new)
        exec(compile(block, str(page), "exec"), namespace)
        states.append(dict(namespace))
    return states


def _text_block(page: pathlib.Path, start: str) -> str:
    (block,) = [
        b
        for b in re.findall(r"^```text\n(.*?)^```", page.read_text(), flags=re.M | re.S)
        if b.startswith(start)
    ]
    return " ".join(block.split())


def _check_before_the_robot(states, run):
    (ns,) = states
    result, system = ns["result"], ns["system"]
    assert result.n == 64 and not len(result.failed_indices)
    # results.npz and summary.json: per member saturation_fraction, estimate_error_max.
    npz = np.load(result.save(run.path / "run") / "results.npz")
    assert npz["saturation_fraction"].shape == (64, 2)
    assert npz["estimate_error_max"].shape == (64,)
    assert np.all((npz["saturation_fraction"] >= 0) & (npz["saturation_fraction"] <= 1))
    # Sampling and noise: no certificate, and the count of H(0)/lambda moves.
    summary = json.loads((run.path / "run" / "summary.json").read_text())
    assert summary["balance"] == "none" and summary["certificate_holds"] is False
    assert summary["l2_bound_violations"] is None
    assert isinstance(summary["l2_bound_exceeded_not_a_guarantee"], int)
    assert {"saturation_fraction_max", "estimate_error_max"} <= summary["percentiles"].keys()
    # Projection: the sampled estimates never leave [0.1, 10] x nominal (friction >= 0).
    box = phadapt.Projection.relative(system.nominal)
    assert np.all(npz["estimates_final"] >= np.asarray(box.lower))
    assert np.all(npz["estimates_final"] <= np.asarray(box.upper))


def _check_controllers(states, run):
    ns = states[-1]
    gains, trajectory = ns["gains"], ns["trajectory"]
    np.testing.assert_array_equal(gains.kp, np.diag([20.0, 20.0]))
    np.testing.assert_array_equal(gains.kd, np.diag([10.0, 10.0]))
    np.testing.assert_array_equal(gains.ka, np.diag([3.0, 3.0, 10.0, 10.0]))
    qd, dqd, ddqd = trajectory.derivatives(0.7)  # q_id = c_i sin(omega_i t)
    np.testing.assert_allclose(qd, [np.sin(0.7)] * 2, rtol=1e-12)
    np.testing.assert_allclose(dqd, [np.cos(0.7)] * 2, rtol=1e-12)
    np.testing.assert_allclose(ddqd, [-np.sin(0.7)] * 2, rtol=1e-12)
    sol = ns["sol"]  # AdaptivePH satisfies the energy balance (38) exactly
    assert bool(sol.succeeded) and sol.balance == "exact"
    assert float(abs(sol.energy_residual).max()) < 1e-10
    # Projection.relative(nominal): [0.1, 10] x nominal, friction (nominal 0) >= 0.
    nominal = np.asarray(ns["system"].nominal)
    adaptation = ns["law"].adaptation
    assert isinstance(adaptation, phadapt.Projection)
    np.testing.assert_allclose(adaptation.lower, 0.1 * nominal)
    np.testing.assert_allclose(adaptation.upper, np.where(nominal == 0, np.inf, 10 * nominal))


def _check_monte_carlo(states, run):
    res = states[0]["res"]
    assert res.n == 1024 and list(res.trajectory_indices) == [0, 1]
    assert res.trajectories.q.shape == (2, 401, 2)
    npz = np.load(run.path / "mc" / "results.npz")
    listed = "q0 p0 params_real qbar_final estimates_final ise settling_time"
    for name in (listed + " ybar_l2_squared l2_bound status").split():
        assert npz[name].shape[0] == 1024, name
    assert npz["params_real"].shape == (1024, 4)  # (m1, m2, d1, d2)
    summary = json.loads((run.path / "mc" / "summary.json").read_text())
    listed = "n n_failed failed_members percentiles wall_time_s trajectories_per_second"
    assert set(listed.split()) <= summary.keys()
    # What the page says of 100,000 members: 31 % not settled by 40 s, median settling
    # time 20.4 s, median ||qbar(40)|| 7.2e-3 rad, none failed, (45) held for all.
    settling = res.summary()["percentiles"]["settling_time"]
    assert abs(settling["p50"] - 20.4) < 0.3 and settling["p75"] is None
    assert 0.25 < summary["n_not_settled"] / 1024 < 0.35
    assert 6e-3 < summary["percentiles"]["qbar_final_norm"]["p50"] < 9e-3
    assert summary["n_failed"] == 0 and summary["l2_bound_violations"] == 0
    # Several hosts: one process standing in for them.
    assert states[1]["res"].n == 1024 and run.initialized == [()]


def _check_simulation(states, run):
    sol = states[0]["sol"]
    assert sol.ts.shape == (801,) and sol.q.shape == (801, 2) and float(sol.ts[-1]) == 40.0
    assert bool(sol.succeeded) and sol.balance == "exact"
    assert float(abs(sol.energy_residual).max()) < 1e-10
    for field in "p zhat qbar ybar u estimates lyapunov dissipation control_effort".split():
        assert getattr(sol, field).shape[0] == 801, field
    # The integrals are states of the ODE, not sums of the saved samples (but close).
    square = np.sum(np.asarray(sol.qbar) ** 2, axis=1)
    trapezoid = np.sum(0.5 * (square[1:] + square[:-1]) * np.diff(np.asarray(sol.ts)))
    assert abs(float(sol.ise[-1]) - trapezoid) < 1e-2 * trapezoid
    assert float(sol.ybar_l2_squared[-1]) <= float(sol.l2_bound)  # (45)
    # The table of JOB_DEFAULTS is what the code holds.
    text = (DOCS / "simulation.md").read_text()
    for job, defaults in phadapt._sim.JOB_DEFAULTS.items():
        row = re.search(
            rf'^\| `"{job}"`[^|]*\| (.+?) \| (.+?) \| (.+?) \| (.+?) \|', text, re.M
        )
        rtol, atol, dt0, max_steps = row.groups()
        assert (float(rtol), float(atol)) == (defaults.rtol, defaults.atol), job
        assert dt0 == ("diffrax's choice" if defaults.dt0 is None else str(defaults.dt0)), job
        assert int(max_steps.replace(",", "")) == defaults.max_steps, job
    opts, fixed = states[1]["opts"], states[1]["fixed"]
    assert (opts.stepsize_controller.rtol, opts.stepsize_controller.atol) == (1e-10, 1e-12)
    assert float(abs(states[1]["sol"].energy_residual).max()) < 1e-11
    assert isinstance(fixed.solver, phadapt.ClassicalRK4) and float(fixed.dt0) == 1 / 64
    # Sampled, noisy, limited: honest certificates.
    sampled = states[2]["sol"]
    assert sampled.ts.shape == (801,) and bool(sampled.succeeded)
    assert sampled.balance == "none" and not sampled.certificate_holds
    assert sampled.saturation_fraction.shape == (2,)
    assert np.all((sampled.saturation_fraction >= 0) & (sampled.saturation_fraction <= 1))


def _check_systems(states, run):
    pendulum = states[0]["pendulum"]
    assert pendulum.parameter_names == ("m", "c") and pendulum.dof == 1
    np.testing.assert_allclose(pendulum.parameter_error, [0.2, 0.3])  # z = real - nominal
    # The A.4 message the page quotes, for the pendulum with its length uncertain.
    uncertain = {"m": (0.8, 1.0), "c": (0.0, 0.3), "l": (0.4, 0.5)}
    fns = {f: getattr(pendulum, f) for f in ("mass_matrix", "potential", "damping")}
    with pytest.raises(ValueError) as err:
        phadapt.check_affine(phadapt.MechanicalSystem(dof=1, uncertain=uncertain, **fns))
    quoted = _text_block(DOCS / "systems.md", "ValueError: Assumption A.4")
    assert f"ValueError: {err.value}" == quoted
    arm = states[1]["arm"]
    assert arm.system is states[1]["system"] and arm.system.dof == 7  # fingers locked
    assert arm.chain.joint_names == tuple(f"panda_joint{j}" for j in range(1, 8))
    assert float(arm.system.constants["payload.m"]) == 1.0
    assert float(arm.system.constants["d1"]) == 0.5  # Friction(viscous=0.5)
    case = states[2]["case"]
    assert case.system.dof == 7 and isinstance(case.robot, phadapt.robots.RobotModel)
    np.testing.assert_array_equal(case.torque_limits, [87.0] * 4 + [12.0] * 3)
    payload = phadapt.robots.parameter_names("payload")
    assert case.system.parameter_names == (*payload, "d1")
    real = dict(zip(case.system.parameter_names, np.asarray(case.system.real), strict=True))
    assert real["payload.m"] == 2.0 and real["d1"] == 0.5
    assert not np.any(case.system.nominal)  # nominal: no payload, d1 = 0
    assert isinstance(states[2]["controller"], phadapt.AdaptivePH)


def _check_tuning(states, run):
    (ns,) = states
    result = ns["result"]
    assert result.steps == 10 and len(result.loss_history) == 10
    assert all(b < a for a, b in itertools.pairwise(result.loss_history))
    # The held-out batch is the table's: J = 0.03817 with the paper's gains.
    heldout = result.heldout
    assert abs(heldout["initial"] - 0.03817) < 5e-6, heldout
    assert abs(heldout["final"] - 0.02396) < 5e-5, heldout
    assert heldout["failed_initial"] == heldout["failed_final"] == 0
    assert str(heldout) in run.out
    for name in ("kp", "kd", "ka"):
        assert all(v > 0 for v in result.final_gains[name]), result.final_gains


PAGES = {
    "before_the_robot.md": (_check_before_the_robot, {}),
    "controllers.md": (_check_controllers, {}),
    # One process for the hosts, and a size CI can run (the same chunks as above).
    "monte_carlo.md": (_check_monte_carlo, {"1_000_000": "1024", "chunk=8192": "chunk=256"}),
    "simulation.md": (_check_simulation, {}),
    "systems.md": (_check_systems, {}),
    "tuning.md": (_check_tuning, {}),
}


def test_every_page_with_python_code_is_run():
    pages = {p.name for p in DOCS.rglob("*.md") if _python_blocks(p)}
    assert pages == {"index.md", *PAGES}


@pytest.mark.slow  # each page's code runs whole, compiles included
@pytest.mark.parametrize("page", PAGES)
def test_page_code_runs_and_says_what_it_does(page, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # res.save("mc")
    monkeypatch.setenv("MPLBACKEND", "agg")
    initialized = []  # one process stands in for the hosts of monte_carlo.md
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: initialized.append(a))
    check, substitutions = PAGES[page]
    states = _run_page(DOCS / page, substitutions)
    run = types.SimpleNamespace(
        path=tmp_path, out=capsys.readouterr().out, initialized=initialized
    )
    check(states, run)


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


def _phadapt_commands(line: str, shorthand: bool) -> list[tuple[list[str], bool]]:
    """``(arguments, shorthand)`` of each ``phadapt ...`` command on one shell line
    (``a && b`` and ``# comments`` understood); a ``...`` makes it shorthand."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    commands = [([], shorthand)]
    for token in lexer:
        if token in ("&&", "||", ";", "|"):
            commands.append(([], shorthand))
        elif token == "...":
            commands[-1] = (commands[-1][0], True)
        else:
            commands[-1][0].append(token)
    return [(args[1:], short) for args, short in commands if args[:1] == ["phadapt"]]


def _documented_commands() -> list[tuple[str, list[str], bool]]:
    """``(file, arguments, shorthand)`` of every ``phadapt`` command line in the docs and
    the READMEs: the lines of their bash/console blocks (``$`` prompts, ``\\``
    continuations) and, as shorthand, their inline code spans (`phadapt tune`)."""
    found = []
    for page in (ROOT / "README.md", ROOT / "benchmarks" / "README.md", *DOCS.rglob("*.md")):
        name, text = page.relative_to(ROOT).as_posix(), page.read_text()
        fence = r"^```(\w*)[^\n]*\n(.*?)^```"
        for lang, block in re.findall(fence, text, flags=re.M | re.S):
            if lang in ("bash", "console", "sh", "shell"):
                for line in block.replace("\\\n", " ").splitlines():
                    commands = _phadapt_commands(line.removeprefix("$ "), shorthand=False)
                    found += [(name, args, short) for args, short in commands]
        prose = re.sub(fence, "", text, flags=re.M | re.S)
        for span in re.findall(r"`(phadapt\s[^`]*)`", prose):
            found += [(name, args, True) for args, _ in _phadapt_commands(span, True)]
    return found


def test_documented_command_lines_parse(capsys):
    """Every documented ``phadapt ...`` command line parses with the real parser (its
    flags exist, its values are accepted) and names a system that exists; nothing runs.
    Shorthand (`phadapt montecarlo --n 1024` in prose, a ``...`` in a block) may leave out
    the output folder, ``--out``."""
    commands = _documented_commands()
    assert len(commands) >= 40
    assert {args[0] for _, args, _ in commands} >= {
        "reproduce",
        "tune",
        "montecarlo",
        "compare",
        "systems",
    }
    (subcommands,) = [
        action.choices
        for action in phadapt.cli.build_parser()._actions
        if isinstance(action, argparse._SubParsersAction)
    ]
    systems = set(phadapt.SYSTEMS)
    wrong = []
    for name, args, shorthand in commands:
        line = f"{name}: phadapt {shlex.join(args)}"
        takes_out = (
            args[0] in subcommands and "--out" in subcommands[args[0]]._option_string_actions
        )
        if shorthand and takes_out and "--out" not in args:
            args = [*args, "--out", "OUT"]
        try:
            parsed = phadapt.cli.build_parser().parse_args(args)
        except SystemExit:
            wrong.append(f"{line}: {capsys.readouterr().err.strip()}")
            continue
        system = getattr(parsed, "system", None) or "planar_2r"
        if system not in systems and f"{system.partition(':')[0]}:K" not in systems:
            wrong.append(f"{line}: no system {system!r} (phadapt.SYSTEMS)")
    assert not wrong, "\n".join(wrong)


def test_benchmarks_page_includes_the_benchmarks_readme():
    hooks = _hooks()

    class Config:
        config_file_path = str(ROOT / "mkdocs.yml")

    assert hooks.BENCHMARKS_MARKER in (DOCS / "benchmarks.md").read_text()
    text = hooks.benchmarks_readme(Config())
    assert "python benchmarks/run.py" in text
    assert "../docs/" not in text


# -- the Examples pages: committed full-size executed copies, loaded offline ---------


def test_executed_notebooks_are_fresh():
    """Fails when a notebook changed since its executed copy ran (no execution here)."""
    notebooks = _hooks().executed_notebooks()
    problems = notebooks.problems()
    assert not problems, (
        f"docs/examples/ is out of date: {problems}; run `{notebooks.REFRESH_COMMAND}` "
        "(it executes the stale notebooks at full size) and commit the copies"
    )


def test_executed_notebooks_are_full_size_and_free_of_machine_noise():
    notebooks = _hooks().executed_notebooks()
    copies = sorted(notebooks.EXECUTED.glob("*.ipynb"))
    assert copies
    total = 0
    for copy in copies:
        text = copy.read_text()
        total += len(text.encode())
        executed = json.loads(text)
        assert executed["metadata"]["phadapt"]["sizes"] == "full", copy.name
        code = [cell for cell in executed["cells"] if cell["cell_type"] == "code"]
        assert all(cell["execution_count"] for cell in code), f"{copy.name} did not run"
        assert any(
            output["output_type"] == "display_data" for c in code for output in c["outputs"]
        ), f"{copy.name}: no figure"
        assert not any("execution" in cell["metadata"] for cell in executed["cells"])
        assert "version" not in executed["metadata"].get("language_info", {})
        assert str(ROOT) not in text and "/tmp/" not in text, copy.name
        streams = [
            _cell_text({"source": o["text"]}) for c in code for o in c["outputs"] if "text" in o
        ]
        assert not any(re.search(r"\d+%\|", t) for t in streams), f"{copy.name}: a progress bar"
    assert total < 8_000_000, f"{total / 1e6:.1f} MB of executed notebooks"


def test_notebook_hash_covers_the_code_and_markdown_only():
    notebooks = _hooks().executed_notebooks()
    source = json.loads(notebooks.sources()[0].read_text())
    digest = notebooks.source_sha256(source)
    for cell in source["cells"]:  # what changes on a save or a run
        cell["id"] = "renamed"
        cell["metadata"] = {"collapsed": True}
        if cell["cell_type"] == "code":
            cell["outputs"] = [{"output_type": "stream", "name": "stdout", "text": "1\n"}]
            cell["execution_count"] = 7
    assert notebooks.source_sha256(source) == digest
    code = next(cell for cell in source["cells"] if cell["cell_type"] == "code")
    code["source"] = _cell_text(code) + "\n"
    assert notebooks.source_sha256(source) != digest
    source["cells"][0]["source"] = _cell_text(source["cells"][0]) + " (changed)"
    code["source"] = code["source"][:-1]
    assert notebooks.source_sha256(source) != digest  # a markdown cell changed


def _cell_text(cell) -> str:
    return cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])


def test_pages_load_no_asset_from_another_host():
    """The check docs/_hooks.py applies to every built page catches CDN scripts, styles
    and fonts; a notebook page, rendered as mkdocs-jupyter does with mkdocs.yml's
    settings, passes it, and the MathJax files it names ship with the docs extra."""
    hooks = _hooks()
    convert = pytest.importorskip("mkdocs_jupyter.convert")
    yaml = pytest.importorskip("yaml")
    remote = [
        '<script src="https://cdnjs.cloudflare.com/ajax/libs/mathjax/2.7.7/latest.js">',
        "<link rel='stylesheet' href='//fonts.googleapis.com/css?family=Roboto'>",
        '<style>@import url("https://fonts.example/a.css");</style>',
        '<script type="module">await import("https://cdn.example/mermaid.mjs")</script>',
    ]
    for html in remote:
        assert hooks.remote_assets(html), html
    assert not hooks.remote_assets('<script src="../../assets/mathjax/MathJax.js?config=X">')
    assert not hooks.remote_assets('<a href="https://github.com/">links are not loads</a>')

    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    assert config["theme"]["font"] is False  # Material would fetch Google Fonts
    for key in ("extra_javascript", "extra_css"):
        assert not any(re.match(r"(https?:)?//", url) for url in config.get(key, [])), key
    (jupyter,) = [p["mkdocs-jupyter"] for p in config["plugins"] if "mkdocs-jupyter" in p]
    mathjax_url = jupyter["custom_mathjax_url"]
    assert not jupyter.get("include_requirejs", False)  # require.js comes from a CDN
    copy = sorted(hooks.executed_notebooks().EXECUTED.glob("*.ipynb"))[0]
    page = hooks.without_mermaid_loader(
        convert.nb2html(str(copy), custom_mathjax_url=mathjax_url)
    )
    assert mathjax_url in page and not hooks.remote_assets(page)
    assert hooks.remote_assets(convert.nb2html(str(copy)))  # nbconvert's default: the CDN
    path, _, query = mathjax_url.partition("?")
    static = hooks.mathjax_source()
    assert (static / path.removeprefix(f"../../{hooks.MATHJAX_DIR}/")).is_file()
    configs = [f"config/{name}.js" for name in query.removeprefix("config=").split(",")]
    assert hooks.MATHJAX_LOCAL_CONFIG in configs  # the fonts the package ships
    for name in configs:
        assert name == hooks.MATHJAX_LOCAL_CONFIG or (static / name).is_file(), name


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_float64_is_on_by_default():
    out = subprocess.run(
        [sys.executable, "-c", "import jax, phadapt; print(jax.config.jax_enable_x64)"],
        env={k: v for k, v in os.environ.items() if k != "PHADAPT_ENABLE_X64"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.stdout.strip() == "True", out.stderr[-3000:]
