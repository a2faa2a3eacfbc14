"""Gain tuning: gradients against finite differences, positivity, exact resume."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phadapt
from phadapt._tuning._gradient import (
    PositiveGains,
    TuningCost,
    batch_cost,
    batch_cost_and_grad,
    sample_initial_states,
    tune,
)
from phadapt.cli import main

SHORT = TuningCost(horizon=5.0)


@pytest.fixture(scope="module")
def paper_case():
    system = phadapt.planar_2r()
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    return system, controller


def test_gradient_matches_central_differences(paper_case):
    """jax.grad through diffrax against central differences, paper case, T = 20 s."""
    system, controller = paper_case
    cost = TuningCost()
    x0s = sample_initial_states(system, controller, cost, 4, jax.random.PRNGKey(3))
    params = PositiveGains.from_gains(controller.gains)
    _, _, grads = batch_cost_and_grad(params, system, controller, x0s, cost)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    flat_grad, _ = jax.flatten_util.ravel_pytree(grads)
    eps = 1e-5  # relative to log-gains of order 1-3: truncation ~1e-10, rounding ~1e-9
    for i in range(flat.shape[0]):
        e = jnp.zeros_like(flat).at[i].set(eps)
        up = batch_cost(unravel(flat + e), system, controller, x0s, cost)[0]
        down = batch_cost(unravel(flat - e), system, controller, x0s, cost)[0]
        fd = float((up - down) / (2 * eps))
        assert float(flat_grad[i]) == pytest.approx(fd, rel=1e-4, abs=1e-9), i


@pytest.mark.parametrize("parameterization", ["log", "cholesky"])
def test_positive_gains_round_trip_and_stay_positive(parameterization):
    gains = phadapt.Gains(
        kp=jnp.array([[20.0, 3.0], [3.0, 15.0]])
        if parameterization == "cholesky"
        else [20, 15],
        kd=[10.0, 12.0],
        ka=[3.0, 3.0, 10.0, 10.0],
    )
    params = PositiveGains.from_gains(gains, parameterization)
    back = params.to_gains()
    for name in ("kp", "kd", "ka"):
        np.testing.assert_allclose(getattr(back, name), getattr(gains, name), rtol=1e-12)
    noisy = jax.tree_util.tree_map(
        lambda x: x + 3.0 * jax.random.normal(jax.random.PRNGKey(0), x.shape), params
    )
    for g in (noisy.to_gains().kp, noisy.to_gains().kd, noisy.to_gains().ka):
        assert np.all(np.linalg.eigvalsh(np.asarray(g)) > 0)


def test_resume_equals_uninterrupted_run(paper_case, tmp_path):
    system, controller = paper_case
    kwargs = dict(
        train_batch=4, heldout_batch=4, seed=5, cost=SHORT, progress=False, checkpoint_every=2
    )
    full = tune(system, controller, steps=4, checkpoint_dir=tmp_path / "full", **kwargs)
    tune(system, controller, steps=2, checkpoint_dir=tmp_path / "split", **kwargs)
    resumed = tune(
        system, controller, steps=4, checkpoint_dir=tmp_path / "split", resume=True, **kwargs
    )
    assert resumed.loss_history == full.loss_history
    for a, b in zip(
        jax.tree_util.tree_leaves(resumed.params),
        jax.tree_util.tree_leaves(full.params),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert resumed.heldout == full.heldout
    with pytest.raises(ValueError, match="seed"):
        tune(
            system,
            controller,
            steps=4,
            checkpoint_dir=tmp_path / "split",
            resume=True,
            **{**kwargs, "seed": 6},
        )


def test_descent_lowers_cost_and_keeps_gains_positive(paper_case):
    system, controller = paper_case
    result = tune(
        system,
        controller,
        steps=8,
        train_batch=4,
        heldout_batch=8,
        seed=1,
        cost=SHORT,
        progress=False,
    )
    assert result.loss_history[-1] < 0.9 * result.loss_history[0]
    assert result.heldout["final"] < result.heldout["initial"]
    for values in result.final_gains.values():
        assert np.all(np.isfinite(values)) and np.all(np.asarray(values) > 0)


def test_tune_cli_writes_report(tmp_path):
    out = tmp_path / "tune"
    args = [
        "tune",
        "--steps",
        "2",
        "--batch",
        "4",
        "--heldout",
        "4",
        "--t1",
        "5",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    report = json.loads((out / "tuning.json").read_text())
    assert set(report) >= {"cost", "initial_gains", "final_gains", "loss_history", "heldout"}
    assert report["cost"]["T"] == 5.0 and report["cost"]["w_u"] == 1e-4
    assert len(report["loss_history"]) == 2
    assert set(report["final_gains"]) == {"kp", "kd", "ka"}
    assert report["baseline"]["evaluations"] >= 1
    for name in ("loss.png", "envelope.png"):
        assert (out / name).stat().st_size > 10_000
    assert main([*args, "--steps", "3", "--resume", str(out)]) == 0
    assert len(json.loads((out / "tuning.json").read_text())["loss_history"]) == 3
