"""The comparison (shared set, per-member metrics against single solves, CLI) and the
persistent-excitation diagnostic (against a numpy loop over the hand regressor)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import regressor_2r

import phadapt
from phadapt import compare, default_controllers, format_table
from phadapt._analysis._excitation import desired_excitation, excitation, solution_excitation
from phadapt.cli import main
from phadapt.paper._excitation_study import study_references

CONTROLLERS = ("slotine_li", "computed_torque")
# The CLI test reuses these shapes, so its solves hit the fixture's compiled code.
SETUP = dict(n=3, key=jax.random.key(5), t1=6.0, num_save=61, chunk=2)


@pytest.fixture(scope="module")
def comparison(paper):
    system = paper[0]
    return compare(system, default_controllers(system, names=CONTROLLERS), **SETUP)


def test_compare_members_equal_single_solves(paper, comparison):
    """Same draws for every controller, and each member's metrics equal a simulate()
    of that plant and initial state (chunk 2 with padding for n = 3)."""
    system, gains, trajectory = paper
    sample = phadapt.UniformSampler()
    key = jax.random.key(5)
    for i in range(3):
        draw = sample(
            jax.random.fold_in(key, i), i, system, phadapt.AdaptivePH(system, trajectory, gains)
        )
        np.testing.assert_allclose(comparison.q0[i], draw.q0, rtol=1e-15)
        np.testing.assert_allclose(comparison.params_real[i], draw.theta, rtol=1e-15)
    # One law against single solves (each costs a compile); computed torque goes
    # through the same vmapped code.
    laws = {"slotine_li": phadapt.SlotineLi}
    ts = comparison.ts
    for name in laws:
        m = comparison.metrics[name]
        i = 2
        plant = system.with_real(comparison.params_real[i])
        sol = phadapt.simulate(
            plant,
            laws[name](plant, trajectory, gains),
            q0=comparison.q0[i],
            p0=comparison.p0[i],
            ts=ts,
            options=phadapt.solver_options("simulate", rtol=1e-10, atol=1e-12),
        )
        assert m["status"][i] == phadapt.Status.SUCCESS
        assert m["ise"][i] == pytest.approx(float(sol.ise[-1]), rel=1e-4)
        assert m["peak_torque"][i] == pytest.approx(float(np.max(np.abs(sol.u))), rel=1e-4)
        err = np.linalg.norm(np.asarray(sol.estimates[-1]) - comparison.params_real[i])
        assert m["parameter_error_final"][i] == pytest.approx(err, rel=1e-3)
        norm = np.linalg.norm(np.asarray(sol.qbar), axis=1)
        np.testing.assert_allclose(m["qbar_norm"][i], norm, rtol=1e-4, atol=1e-7)
    # Non-adaptive: the estimates are the nominal model, the error does not move.
    ct = comparison.metrics["computed_torque"]
    np.testing.assert_allclose(ct["parameter_error_final"], ct["parameter_error_initial"])
    # The Slotine-Li certificate never increases.
    assert np.max(comparison.metrics["slotine_li"]["lyapunov_max_increase"]) <= 1e-9


def test_compare_table_rows(comparison):
    rows = {r["controller"]: r for r in comparison.rows()}
    assert set(rows) == set(CONTROLLERS)
    for name, r in rows.items():
        m = comparison.metrics[name]
        assert r["failures"] == 0 and r["n"] == 3
        assert r["ise_median"] == pytest.approx(float(np.median(m["ise"])))
        assert r["peak_torque_max"] == pytest.approx(float(np.max(m["peak_torque"])))
    table = format_table(comparison)
    assert "Slotine-Li" in table and "computed torque" in table
    assert format_table(comparison, markdown=True).count("\n") == len(CONTROLLERS) + 1


def test_compare_rejects_bad_input(paper):
    system = paper[0]
    with pytest.raises(ValueError, match="Unknown controller"):
        default_controllers(system, names=("pid",))
    laws = default_controllers(system, names=("nominal", "pd_plus"))
    with pytest.raises(ValueError, match="positive int"):
        compare(system, laws, n=0)
    with pytest.raises(ValueError, match="must be an AbstractController.*got str"):
        compare(system, {"nominal": "nominal"}, n=1)
    with pytest.raises(ValueError, match="got one NominalTracking; write \\[controller\\]"):
        compare(system, laws["nominal"], n=1)
    with pytest.raises(ValueError, match="both be called 'nominal'"):
        compare(system, [laws["nominal"], laws["nominal"]], n=1)
    with pytest.raises(TypeError, match="seed"):
        compare(system, laws, n=1, seed=0)


def test_compare_names_a_sequence_by_its_laws(paper):
    """A sequence is named as `CONTROLLERS` names the laws, other laws by class name."""
    from phadapt._batch._compare import _named

    system = paper[0]
    laws = default_controllers(system, names=("slotine_li", "nominal"))
    assert list(_named(list(laws.values()))) == ["slotine_li", "nominal"]
    assert list(_named({"mine": laws["nominal"]})) == ["mine"]


def test_compare_cli(tmp_path, capsys, comparison):
    args = ["compare", "--out", str(tmp_path), "--n", "3", "--seed", "5", "--t1", "6"]
    args += ["--num-save", "61", "--chunk", "2"]
    assert main([*args, "--controllers", *CONTROLLERS]) == 0
    summary = json.loads((tmp_path / "compare.json").read_text())
    assert [r["controller"] for r in summary["rows"]] == list(CONTROLLERS)
    for row, ref in zip(summary["rows"], comparison.rows(), strict=True):
        assert row["ise_median"] == pytest.approx(ref["ise_median"], rel=1e-12)
    assert (tmp_path / "compare.png").stat().st_size > 10_000
    assert "Slotine-Li" in (tmp_path / "compare.md").read_text()
    assert "peak |u|" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:  # the parser refuses it, in one line
        main([*args, "--param-spread", "1.5"])
    assert refused.value.code == 2
    assert "--param-spread: must lie in [0, 1)" in capsys.readouterr().err


# -- persistent excitation ---------------------------------------------------------------


def _reference_levels(ts, q, y, w, a, steps):
    """lambda_min of the windowed integral of Delta^T Delta, by a plain loop."""
    grams = np.stack(
        [
            regressor_2r(q[j], y[j], w[j], a[j]).T @ regressor_2r(q[j], y[j], w[j], a[j])
            for j in range(ts.size)
        ]
    )
    levels = []
    for end in range(steps, ts.size):
        window = np.trapezoid(grams[end - steps : end + 1], ts[end - steps : end + 1], axis=0)
        levels.append(np.linalg.eigvalsh(window)[0])
    return np.array(levels)


def test_excitation_matches_a_loop(paper):
    system, gains, _ = paper
    trajectory = phadapt.Sinusoid((1.0, 0.7), (1.0, 1.5))
    ts = np.linspace(0.0, 12.0, 241)
    rng = np.random.default_rng(0)
    q = np.sin(ts)[:, None] * np.array([1.0, 0.7]) + 0.05 * rng.normal(size=(ts.size, 2))
    y = rng.normal(size=(ts.size, 2))
    exc = excitation(system, trajectory, gains, ts, q, y, window=4.0)
    derivs = jax.vmap(trajectory.derivatives)(jnp.asarray(ts))
    w, a = np.asarray(derivs[1]), np.asarray(derivs[2])
    ref = _reference_levels(ts, q, y, w, a, steps=80)
    np.testing.assert_allclose(exc.ts, ts[80:])
    np.testing.assert_allclose(exc.lambda_min, ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="multiple of the grid step"):
        excitation(system, trajectory, gains, ts, q, y, window=4.01)


@pytest.mark.slow
def test_excitation_explains_parameter_convergence(paper):
    """The paper's sinusoid is persistently exciting and the estimates converge; on a
    constant reference Delta vanishes on the desired motion and they do not."""
    system, gains, _ = paper
    references = study_references()
    sine = references["paper sinusoid sin(t)"]
    slow = references["slow sinusoid sin(t/4)"]
    const = references["constant (0.5, -0.3)"]
    desired = {
        name: desired_excitation(system, ref, gains, window=10.0, t1=30.0, dt=0.1)
        for name, ref in (("sine", sine), ("slow", slow), ("const", const))
    }
    levels = {name: float(d.level) for name, d in desired.items()}
    assert levels["sine"] > 0.5
    assert 0.0 < levels["slow"] < 1e-2 * levels["sine"]
    assert levels["const"] == 0.0
    errors = {}
    for name, ref in (("sine", sine), ("const", const)):
        controller = phadapt.AdaptivePH(system, ref, gains)
        sol = phadapt.simulate(system, controller, t1=30.0, num_save=301)
        errors[name] = float(np.linalg.norm(sol.estimates[-1] - system.real))
        along = solution_excitation(system, controller, sol, window=10.0)
        # Once qbar is small the closed loop's windows see the desired motion's.
        last = float(desired[name].lambda_min[-1])
        assert float(along.lambda_min[-1]) == pytest.approx(last, rel=1e-2, abs=1e-9)
    start = float(np.linalg.norm(system.nominal - system.real))
    assert errors["sine"] < 0.05 * start
    assert errors["const"] > 0.8 * start
