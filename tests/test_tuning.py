"""Gain tuning: gradients against finite differences, positivity, exact resume."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phadapt
from phadapt._tuning import (
    PositiveGains,
    TuningCost,
    TuningProblem,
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


@pytest.mark.slow
def test_gradient_matches_central_differences(paper_case):
    """jax.grad through diffrax against central differences, paper case, T = 20 s."""
    system, controller = paper_case
    cost = TuningCost()
    x0s = sample_initial_states(system, controller, cost, 4, jax.random.key(3))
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
        lambda x: x + 3.0 * jax.random.normal(jax.random.key(0), x.shape), params
    )
    for g in (noisy.to_gains().kp, noisy.to_gains().kd, noisy.to_gains().ka):
        assert np.all(np.linalg.eigvalsh(np.asarray(g)) > 0)


@pytest.mark.slow
def test_resume_equals_uninterrupted_run(paper_case, tmp_path):
    system, controller = paper_case
    problem = TuningProblem(train_batch=4, heldout_batch=4, key=jax.random.key(5), cost=SHORT)
    kwargs = dict(problem=problem, progress=False, checkpoint_every=2)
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
    split = dict(steps=4, checkpoint_dir=tmp_path / "split", resume=True)
    for changes, message in (
        ({"key": jax.random.key(6)}, "another key"),
        ({"options": phadapt.solver_options("tuning", rtol=1e-6)}, "another rtol"),
    ):
        changed = dict(kwargs, problem=dataclasses.replace(problem, **changes))
        with pytest.raises(ValueError, match=message):
            tune(system, controller, **split, **changed)
    for old in ("seed", "key", "train_batch"):  # the problem's now
        with pytest.raises(TypeError, match=old):
            tune(system, controller, steps=1, **{old: 5})


@pytest.mark.slow
def test_descent_lowers_cost_and_keeps_gains_positive(paper_case):
    system, controller = paper_case
    result = tune(
        system,
        controller,
        problem=TuningProblem(
            train_batch=4, heldout_batch=8, key=jax.random.key(1), cost=SHORT
        ),
        steps=8,
        progress=False,
    )
    assert result.loss_history[-1] < 0.9 * result.loss_history[0]
    assert result.heldout["final"] < result.heldout["initial"]
    for values in result.final_gains.values():
        assert np.all(np.isfinite(values)) and np.all(np.asarray(values) > 0)


@pytest.mark.slow
def test_tune_cli_writes_report(tmp_path, capsys):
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
    # The solver options are recorded (tuning.json, run.json) and part of the checkpoint.
    assert report["cost"]["solver"] == "Tsit5, PID rtol=1e-07, atol=1e-09, dt0=0.01"
    arguments = json.loads((out / "run.json").read_text())["arguments"]
    recorded = [arguments[name] for name in ("rtol", "atol", "max_steps")]
    assert recorded == [1e-7, 1e-9, 20_000]
    assert main([*args, "--steps", "4", "--resume", str(out), "--rtol", "1e-6"]) == 2
    assert "another rtol" in capsys.readouterr().err
    assert main([*args, "--fixed-step", "0.01", "--rtol", "1e-6"]) == 2
    assert "--fixed-step takes no --rtol or --atol" in capsys.readouterr().err


# -- the cost made for arms: sampled plants, torque limits, forward mode -------------------

LIMITED = TuningCost(
    horizon=2.0,
    sampler=phadapt.UniformSampler(q0_spread=0.3, param_spread=0.3),
    torque_limits=(8.0, 3.0),
    control_weight=0.1,
    limit_weight=100.0,
    save_rate=100.0,
)


def test_natural_frequency_gains_round_trip_and_stay_positive(paper_case):
    """Kp_j = w_j^2 M_jj, Kd_j = 2 zeta_j w_j M_jj at the start pose, Ka by kind."""
    system, controller = paper_case
    q0 = controller.trajectory(0.0)
    gains = phadapt.Gains.diagonal([20.0, 15.0], [10.0, 12.0], [3.0, 4.0, 10.0, 10.0])
    params = phadapt.NaturalFrequencyGains.from_gains(gains, system, q0)
    assert params.kinds == ("m", "d") and params.kind_of == (0, 0, 1, 1)
    inertia = np.diag(np.asarray(system.mass(q0, system.nominal)))  # by hand
    omega = np.exp(np.asarray(params.log_omega))
    zeta = np.exp(np.asarray(params.log_zeta))
    np.testing.assert_allclose(omega, np.sqrt([20.0, 15.0] / inertia), rtol=1e-13)
    np.testing.assert_allclose(zeta, [10.0, 12.0] / (2 * omega * inertia), rtol=1e-13)
    np.testing.assert_allclose(
        np.exp(np.asarray(params.log_adaptation)), [np.sqrt(12.0), 10.0], rtol=1e-13
    )
    back = params.to_gains()
    for name in ("kp", "kd", "ka"):
        np.testing.assert_allclose(getattr(back, name), getattr(gains, name), rtol=1e-12)
    for seed in range(5):
        key = jax.random.key(seed)
        noisy = jax.tree_util.tree_map(
            lambda x, key=key: x + 3.0 * jax.random.normal(key, x.shape), params
        )
        for g in (noisy.to_gains().kp, noisy.to_gains().kd, noisy.to_gains().ka):
            assert np.all(np.linalg.eigvalsh(np.asarray(g)) > 0)
    described = params.describe()
    assert described["adaptation_by_kind"] == pytest.approx({"m": np.sqrt(12.0), "d": 10.0})


@pytest.mark.parametrize(
    "name, kind",
    [
        ("m1", "m"),
        ("d2", "d"),
        ("payload.m", "mass"),
        ("payload.mcy", "first_moment"),
        ("panda_link7.ixz", "inertia"),
        ("d3", "d"),
    ],
)
def test_parameter_kind(name, kind):
    assert phadapt._tuning.parameter_kind(name) == kind


def test_members_are_the_samplers_draws(paper_case):
    """Member i of the tuning batch is the sampler's draw from fold_in(key, i), as in
    monte_carlo: its plant parameters and initial state."""
    system, controller = paper_case
    key = jax.random.key(7)
    members = phadapt.sample_members(system, controller, LIMITED, 3, key)
    for i in range(3):
        draw = LIMITED.sampler(jax.random.fold_in(key, i), i, system, controller)
        np.testing.assert_array_equal(members.theta[i], draw.theta)
        x0 = phadapt.initial_state(system.with_real(draw.theta), controller, draw.q0, draw.p0)
        np.testing.assert_array_equal(members.x0[i], x0)
    assert not np.allclose(members.theta[0], members.theta[1])


@pytest.mark.slow
def test_member_cost_equals_a_member_simulated_by_hand(paper_case):
    """Each part of J_i against the member re-simulated with `simulate` and the formula
    of `TuningCost` written out with numpy on the same grid."""
    from phadapt._tuning import batch_cost_parts

    system, controller = paper_case
    members = phadapt.sample_members(system, controller, LIMITED, 2, jax.random.key(1))
    params = PositiveGains.from_gains(controller.gains)
    value, parts = batch_cost_parts(params, system, controller, members, LIMITED)
    limits = np.array(LIMITED.torque_limits)
    totals = []
    for i in range(2):
        plant = system.with_real(members.theta[i])
        ts = np.linspace(0.0, 2.0, 201)
        sol = phadapt.simulate(
            plant, controller, q0=members.x0[i][:2], p0=members.x0[i][2:4], ts=ts
        )
        u = np.asarray(sol.u)
        qd, qd1, qd2 = (
            np.asarray(v) for v in jax.vmap(controller.trajectory.derivatives)(jnp.asarray(ts))
        )
        # The torque the desired motion needs with the member's real model, by hand:
        # M(qd) qd'' + C(qd, qd') qd' + D qd' (the planar arm has no gravity).
        u_ref = np.stack(
            [
                np.asarray(plant.mass(qd[j], plant.real)) @ qd2[j]
                + np.asarray(phadapt.coriolis(plant, plant.real, qd[j], qd1[j], qd1[j]))
                + np.asarray(plant.damping_matrix(qd[j], qd1[j], plant.real)) @ qd1[j]
                for j in range(ts.size)
            ]
        )

        def mean(v, ts=ts):
            return np.trapezoid(v, ts) / 2.0

        tracking = float(sol.ise[-1]) / 2.0
        effort = mean(np.sum(((u - u_ref) / limits) ** 2, axis=1))
        penalty = mean(np.sum(np.maximum(np.abs(u) / limits - 1, 0) ** 2, axis=1))
        assert float(parts.tracking[i]) == pytest.approx(tracking, rel=1e-5)
        assert float(parts.effort[i]) == pytest.approx(effort, rel=1e-5)
        assert float(parts.penalty[i]) == pytest.approx(penalty, rel=1e-4, abs=1e-12)
        assert float(parts.peak_torque_ratio[i]) == pytest.approx(
            np.max(np.abs(u) / limits), rel=1e-5
        )
        totals.append(tracking + 0.1 * effort + 100.0 * penalty)
    assert any(float(p) > 0 for p in parts.penalty), "the limits of LIMITED must bind"
    assert float(value) == pytest.approx(np.mean(totals), rel=1e-5)


@pytest.mark.slow
def test_forward_and_reverse_gradients_match_central_differences(paper_case):
    """dJ/d(log w, log zeta, log a) of the arm cost, forward mode and reverse mode,
    against central differences of J."""
    import diffrax

    from phadapt._tuning import start_parameters

    system, controller = paper_case
    members = phadapt.sample_members(system, controller, LIMITED, 2, jax.random.key(2))
    params = start_parameters(system, controller, "natural")
    _, _, forward = batch_cost_and_grad(
        params, system, controller, members, LIMITED, adjoint=diffrax.ForwardMode()
    )
    _, _, reverse = batch_cost_and_grad(
        params,
        system,
        controller,
        members,
        LIMITED,
        adjoint=diffrax.RecursiveCheckpointAdjoint(),
    )
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    fwd = np.asarray(jax.flatten_util.ravel_pytree(forward)[0])
    rev = np.asarray(jax.flatten_util.ravel_pytree(reverse)[0])
    # Sensitivities (the continuous derivative) and the discrete solve's derivative agree
    # to the solver tolerance.
    np.testing.assert_allclose(fwd, rev, rtol=1e-5, atol=1e-10)
    eps = 1e-5
    for i in range(flat.shape[0]):
        e = jnp.zeros_like(flat).at[i].set(eps)
        up = batch_cost(unravel(flat + e), system, controller, members, LIMITED)[0]
        down = batch_cost(unravel(flat - e), system, controller, members, LIMITED)[0]
        fd = float((up - down) / (2 * eps))
        assert fwd[i] == pytest.approx(fd, rel=1e-4, abs=1e-9), i


@pytest.mark.slow
def test_limit_penalty_keeps_the_tuned_gains_inside_the_limits(paper_case):
    """With tight limits the penalty dominates and descent lowers the peak torque; with
    loose limits the penalty is exactly zero."""
    from phadapt._tuning import batch_cost_parts

    system, controller = paper_case
    loose = TuningCost(horizon=2.0, torque_limits=(1e4, 1e4), save_rate=100.0)
    members = phadapt.sample_members(system, controller, loose, 2, jax.random.key(3))
    params = PositiveGains.from_gains(controller.gains)
    _, parts = batch_cost_parts(params, system, controller, members, loose)
    assert np.all(np.asarray(parts.penalty) == 0.0)
    result = tune(
        system,
        controller,
        problem=TuningProblem(
            train_batch=2, heldout_batch=2, key=jax.random.key(3), cost=LIMITED
        ),
        steps=6,
        progress=False,
        learning_rate=0.1,
    )
    before, after = result.heldout["parts_initial"], result.heldout["parts_final"]
    assert after["penalty"] < before["penalty"]
    assert result.heldout["final"] < result.heldout["initial"]


@pytest.mark.slow
def test_slotine_li_is_tuned_through_the_same_cost(paper_case):
    system, _ = paper_case
    controller = phadapt.SlotineLi(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    result = tune(
        system,
        controller,
        problem=TuningProblem(
            train_batch=2,
            heldout_batch=2,
            key=jax.random.key(0),
            cost=SHORT,
            parameterization="natural",
        ),
        steps=3,
        progress=False,
    )
    assert result.loss_history[-1] < result.loss_history[0]
    assert result.tuned["parameterization"] == "natural_frequency"
    assert set(result.final_gains) == {"kp", "kd", "ka"}
    phadapt.Gains.diagonal(**result.final_gains)  # what Gains loads


@pytest.mark.slow
@pytest.mark.parametrize("search", ["nelder_mead_tune", "cma_es_tune"])
def test_gradient_free_baselines_keep_their_budgets(paper_case, search):
    """They take `tune`'s problem: the same key draws the same batches; the result is a
    `TuningResult` whose histories follow the best cost met."""
    system, controller = paper_case
    key = jax.random.key(4)
    run = dict(problem=TuningProblem(train_batch=2, heldout_batch=2, key=key, cost=SHORT))
    train = phadapt.sample_members(system, controller, SHORT, 2, jax.random.split(key)[0])
    params0 = PositiveGains.from_gains(controller.gains)
    j0 = float(batch_cost(params0, system, controller, train, SHORT)[0])
    result = getattr(phadapt, search)(system, controller, max_evals=25, **run)
    assert isinstance(result, phadapt.TuningResult)
    history = result.evaluations
    assert 1 <= len(history) == result.steps <= 25
    best = [row[2] for row in history]
    assert best == result.loss_history
    assert best == sorted(best, reverse=True) and best[-1] <= j0
    assert float(batch_cost(result.params, system, controller, train, SHORT)[0]) == (
        pytest.approx(best[-1])
    )
    assert history[result.tuned["best_step"] - 1][2] == best[-1]
    assert result.optimizer["name"] == search.removesuffix("_tune").replace("_", "-")
    assert result.final_gains == result.params.to_gains().diagonals()
    assert result.heldout["initial"] is not None and "evaluations" in result.to_json()
    timed = getattr(phadapt, search)(
        system, controller, max_evals=10**6, max_seconds=1.0, **run
    ).evaluations
    assert timed[-1][1] < 1.0 + 2.0  # one evaluation past the budget at most


@pytest.mark.slow
def test_resume_refuses_another_system_and_an_edited_history(paper_case, tmp_path):
    """The checkpoint knows its closed loop, and its checksum covers the loss history."""
    from phadapt._tuning._checkpoint import checkpoint_path

    system, controller = paper_case
    problem = TuningProblem(train_batch=2, heldout_batch=2, key=jax.random.key(5), cost=SHORT)
    kwargs = dict(problem=problem, progress=False)
    tune(system, controller, steps=2, checkpoint_dir=tmp_path, **kwargs)
    heavier = system.with_real(system.real * 1.1)
    with pytest.raises(ValueError, match="closed_loop"):
        tune(heavier, controller, steps=3, checkpoint_dir=tmp_path, resume=True, **kwargs)
    path = checkpoint_path(tmp_path)
    data = path.read_bytes()
    head, _, rest = data.partition(b'"loss_history": [')
    edited = head + b'"loss_history": [' + rest.replace(b"0.", b"1.", 1)
    path.write_bytes(edited)
    with pytest.raises(ValueError, match="corrupt"):
        tune(system, controller, steps=3, checkpoint_dir=tmp_path, resume=True, **kwargs)


@pytest.mark.slow
def test_forward_sensitivities_match_central_differences_where_steps_are_stiff():
    """Stiff gains at a loose tolerance: the step sizes sit at the stability limit. The
    sensitivities, integrated under the same error control as the state, agree with
    central differences of J at two step sizes to 1e-6 (reverse mode through the
    frozen steps is off by ~6e-4 here)."""
    import diffrax

    system = phadapt.planar_2r()
    gains = phadapt.Gains.diagonal([400.0, 400.0], [400.0, 400.0], [3.0, 3.0, 10.0, 10.0])
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), gains)
    cost = TuningCost(horizon=5.0, torque_limits=(200.0, 100.0), save_rate=20.0)
    loose = phadapt.solver_options("tuning", rtol=1e-6, atol=1e-8)
    members = phadapt.sample_members(system, controller, cost, 2, jax.random.key(0))
    params = PositiveGains.from_gains(gains)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    direction = np.array(jax.random.normal(jax.random.key(1), flat.shape))
    direction /= np.linalg.norm(direction)
    _, status, grads = batch_cost_and_grad(
        params, system, controller, members, cost, options=loose, adjoint=diffrax.ForwardMode()
    )
    assert np.all(np.asarray(status) == 0)
    slope = float(np.asarray(jax.flatten_util.ravel_pytree(grads)[0]) @ direction)

    def cost_at(f):
        return batch_cost(unravel(f), system, controller, members, cost, options=loose)[0]

    for eps in (1e-3, 1e-4):
        up, down = cost_at(flat + eps * direction), cost_at(flat - eps * direction)
        assert slope == pytest.approx(float(up - down) / (2 * eps), rel=2e-6)


@pytest.mark.slow
def test_tune_cli_takes_the_law_the_gradient_and_the_parameterization(tmp_path):
    out = tmp_path / "sl"
    args = [
        "tune",
        "--law",
        "slotine_li",
        "--gradient",
        "forward",
        "--parameterization",
        "natural",
        "--steps",
        "2",
        "--batch",
        "2",
        "--heldout",
        "2",
        "--t1",
        "2",
        "--baseline",
        "cma-es",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    report = json.loads((out / "tuning.json").read_text())
    assert report["law"] == "slotine_li" and report["optimizer"]["gradient"] == "forward"
    assert report["tuned"]["parameterization"] == "natural_frequency"
    assert set(report["tuned"]["adaptation_by_kind"]) == {"m", "d"}
    assert report["baseline"]["method"].startswith("CMA-ES")
    assert report["baseline"]["evaluations"] >= 1
    phadapt.Gains.diagonal(**report["final_gains"])


@pytest.mark.slow
def test_tune_cli_on_a_robot_draws_payloads_and_respects_limits(tmp_path):
    """A robot's defaults: payloads drawn, effort relative to the torque limits, the
    natural parameterization, forward sensitivities (panda:2, a few steps)."""
    out = tmp_path / "panda"
    args = [
        "tune",
        "--system",
        "panda:2",
        "--steps",
        "2",
        "--batch",
        "2",
        "--heldout",
        "2",
        "--t1",
        "0.5",
        "--no-baseline",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    report = json.loads((out / "tuning.json").read_text())
    assert report["optimizer"] == {
        "name": "adam",
        "learning_rate": 0.1,
        "parameterization": "natural",
        "gradient": "forward",
    }
    assert report["cost"]["torque_limits"] == [87.0, 87.0]
    assert "PayloadSampler" in report["cost"]["distributions"]["sampler"]
    assert set(report["tuned"]["adaptation_by_kind"]) == {"mass", "first_moment", "inertia"}
    parts = report["heldout"]["parts_final"]
    assert 0 < parts["peak_torque_ratio"] < 1 and parts["penalty"] == 0.0


@pytest.mark.slow
def test_an_update_that_fails_a_solve_is_taken_back_at_half_length(paper_case, monkeypatch):
    """The second evaluation fails: the run goes back to the first step's gains and takes
    that update again at half the length (Adam's first update is lr * sign(grad))."""
    import phadapt._tuning._tune as tuning

    system, controller = paper_case
    real = tuning.batch_cost_and_grad
    calls = []

    def flaky(*args, **kwargs):
        value, status, grads = real(*args, **kwargs)
        calls.append(args[0])
        if len(calls) == 2:
            status = status.at[0].set(phadapt.Status.NON_FINITE)
        return value, status, grads

    monkeypatch.setattr(tuning, "batch_cost_and_grad", flaky)
    problem = TuningProblem(train_batch=2, heldout_batch=2, key=jax.random.key(0), cost=SHORT)
    kwargs = dict(problem=problem, progress=False)
    result = tune(system, controller, steps=3, learning_rate=0.2, **kwargs)
    assert len(calls) == 4 and len(result.loss_history) == 3
    full = np.asarray(calls[1].kp_raw - calls[0].kp_raw)  # the update taken back
    half = np.asarray(calls[2].kp_raw - calls[0].kp_raw)
    np.testing.assert_allclose(half, 0.5 * full, rtol=1e-12)
    np.testing.assert_allclose(np.abs(full), 0.2, rtol=1e-4)  # eps of Adam

    def always_failing(*args, **kwargs):
        value, status, grads = real(*args, **kwargs)
        calls.append(args[0])
        if len(calls) > 1:
            status = status.at[0].set(phadapt.Status.NON_FINITE)
        return value, status, grads

    calls.clear()
    monkeypatch.setattr(tuning, "batch_cost_and_grad", always_failing)
    stopped = tune(system, controller, steps=3, learning_rate=0.2, **kwargs)
    assert len(calls) == 2 + tuning.MAX_REJECTED_STEPS
    assert stopped.stopped.startswith("stopped at step 1 of 3: 5 updates taken back")
    assert stopped.loss_history == result.loss_history[:1]
    for name in ("kp", "kd", "ka"):  # the best met: the start
        np.testing.assert_allclose(
            stopped.final_gains[name], stopped.initial_gains[name], rtol=1e-14
        )


def test_members_noise_comes_from_their_key(paper_case):
    """Each member's deployment noise is monte_carlo's stream of the same key,
    ``fold_in(fold_in(key, i), NOISE_STREAM)``, not one fixed key for every run."""
    from phadapt._sim import NOISE_STREAM

    system, controller = paper_case
    key = jax.random.key(11)
    members = phadapt.sample_members(system, controller, SHORT, 3, key)
    for i in range(3):
        want = jax.random.fold_in(jax.random.fold_in(key, i), NOISE_STREAM)
        np.testing.assert_array_equal(
            jax.random.key_data(members.noise_keys[i]), jax.random.key_data(want)
        )
    other = phadapt.sample_members(system, controller, SHORT, 3, jax.random.key(12))
    assert not np.array_equal(
        jax.random.key_data(other.noise_keys), jax.random.key_data(members.noise_keys)
    )
    # No key: the streams of jax.random.key(0), as documented.
    default = phadapt.sample_members(system, controller, SHORT, 3)
    np.testing.assert_array_equal(
        jax.random.key_data(default.noise_keys),
        jax.random.key_data(
            phadapt.sample_members(system, controller, SHORT, 3, jax.random.key(0)).noise_keys
        ),
    )


def test_tuning_takes_the_solver_options_of_every_job(paper_case):
    """``options=`` decides how the cost is solved: the tuning defaults when left out
    (bitwise), other tolerances change J; constant steps are honoured, where the forward
    sensitivities take the same steps as the reverse pass, so the two gradients agree
    to rounding; options with an adjoint of their own are refused (`adjoint=` says it)."""
    import diffrax

    system, controller = paper_case
    cost = TuningCost(horizon=1.0)
    x0s = sample_initial_states(system, controller, cost, 2, jax.random.key(3))
    params = PositiveGains.from_gains(controller.gains)
    default = batch_cost(params, system, controller, x0s, cost)[0]
    given = phadapt.solver_options("tuning")
    assert batch_cost(params, system, controller, x0s, cost, options=given)[0] == default
    loose = phadapt.solver_options("tuning", rtol=1e-3, atol=1e-5)
    assert batch_cost(params, system, controller, x0s, cost, options=loose)[0] != default
    fixed = phadapt.solver_options("tuning", fixed_step=0.01)
    grads = {}
    for mode, adjoint in (
        ("forward", diffrax.ForwardMode()),
        ("reverse", diffrax.RecursiveCheckpointAdjoint()),
    ):
        value, status, g = batch_cost_and_grad(
            params, system, controller, x0s, cost, options=fixed, adjoint=adjoint
        )
        assert np.all(np.asarray(status) == 0)
        assert float(value) == pytest.approx(float(default), rel=1e-6)
        grads[mode] = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    np.testing.assert_allclose(grads["forward"], grads["reverse"], rtol=1e-9, atol=1e-14)
    small = TuningProblem(train_batch=2, heldout_batch=2, cost=cost, options=fixed)
    result = tune(system, controller, problem=small, steps=1, progress=False)
    assert result.cost["solver"] == "Tsit5, constant step, dt0=0.01"
    backsolve = phadapt.solver_options("tuning", adjoint=diffrax.BacksolveAdjoint())
    with pytest.raises(ValueError, match="BacksolveAdjoint.*`adjoint=`"):
        batch_cost(params, system, controller, x0s, cost, options=backsolve)
    with pytest.raises(ValueError, match="`options` must be a SolverOptions, got dict"):
        TuningProblem(options={"rtol": 1e-6})
