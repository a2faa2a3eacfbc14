"""Monte Carlo: batch = loop of single simulations, chunk/device invariance, the L2 bound
(45) member by member, failures flagged, excluded and drawn as such, the CLI (its comparison
run alongside) and the Sec. V sweep."""

import json
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import mass_2r

import phadapt
from phadapt._batch import percentiles
from phadapt._batch._engine import _traced_chunk

N, T1, NUM_SAVE = 8, 3.0, 31
SPREADS = dict(q0_spread=0.6, param_spread=0.4, velocity_spread=0.5)


def run(controller, n=N, **kwargs):
    system = phadapt.planar_2r()
    kwargs.setdefault("sampler", phadapt.UniformSampler(**SPREADS, velocity="ybar"))
    return phadapt.monte_carlo(
        system,
        controller,
        n,
        key=jax.random.key(7),
        t1=T1,
        num_save=NUM_SAVE,
        progress=False,
        **kwargs,
    )


@pytest.fixture(scope="module")
def adaptive(paper_loop):
    return paper_loop[1]


@pytest.fixture(scope="module")
def batch(adaptive):
    """One unchunked batch, with full trajectories for two members."""
    return run(adaptive, chunk=N, trajectories=[1, 6])


def reference_settling_time(ts, err, tol):
    """Loop over the samples backwards; linear interpolation at the last up-crossing."""
    if err[-1] > tol:
        return np.inf
    for i in range(len(ts) - 2, -1, -1):
        if err[i] > tol:
            return ts[i] + (ts[i + 1] - ts[i]) * (err[i] - tol) / (err[i] - err[i + 1])
    return ts[0]


def test_settling_time_by_hand():
    ts = jnp.asarray([0.0, 1.0, 2.0, 3.0, 4.0])
    cases = {
        (1.0, 0.5, 0.005, 0.001, 0.0): 1.0 + 0.49 / 0.495,
        (0.001, 0.02, 0.001, 0.002, 0.0): 1.0 + 0.01 / 0.019,
        (0.001, 0.002, 0.0, 0.0, 0.0): 0.0,
        (0.0, 0.0, 0.0, 0.0, 0.5): np.inf,
    }
    for err, expected in cases.items():
        got = float(phadapt.settling_time(ts, jnp.asarray(err), 0.01))
        assert got == pytest.approx(expected, rel=1e-12)
        assert reference_settling_time(np.asarray(ts), np.asarray(err), 0.01) == pytest.approx(
            expected, rel=1e-12
        )


def test_samples_follow_the_distribution(batch, paper):
    system = paper[0]
    qbar0 = batch.q0  # q_d(0) = 0 for the paper's sinusoid
    assert np.all(np.abs(qbar0) <= SPREADS["q0_spread"]) and np.ptp(qbar0) > 0.1
    rel = batch.params_real / np.asarray(system.real) - 1.0
    assert np.all(np.abs(rel) <= SPREADS["param_spread"]) and np.ptp(rel) > 0.05
    # velocity="ybar": p0 = M_theta(q0) (qd'(0) + ybar(0)), qd'(0) = (1, 1).
    for q0, p0, th in zip(batch.q0, batch.p0, batch.params_real, strict=True):
        ybar0 = np.linalg.solve(mass_2r(q0, th[0], th[1]), p0) - 1.0
        assert np.all(np.abs(ybar0) <= SPREADS["velocity_spread"] + 1e-12)


def test_members_are_their_own_draws_made_outside_the_chunk(batch, adaptive, monkeypatch):
    """Member ``i``'s inputs are the sampler's draw from ``fold_in(key, i)``, and the
    chunk's program generates no random bits itself (they are `_draws`')."""
    import jax
    import jax.extend as jex

    from phadapt._batch import _engine

    system = phadapt.planar_2r()
    sampler = phadapt.UniformSampler(**SPREADS, velocity="ybar")
    key = jax.random.key(7)
    for i in range(N):
        own = sampler(jax.random.fold_in(key, i), jnp.asarray(i), system, adaptive)
        # To rounding: compiled apart, the scaling of a draw may round differently.
        np.testing.assert_allclose(batch.q0[i], own.q0, rtol=1e-15)
        np.testing.assert_allclose(batch.p0[i], own.p0, rtol=1e-15)
        np.testing.assert_allclose(batch.params_real[i], own.theta, rtol=1e-15)

    calls = []
    original = _engine._chunk_jit

    def spy(*args):
        calls.append(args)
        return original(*args)

    monkeypatch.setattr(_engine, "_chunk_jit", spy)
    run(adaptive, n=2, chunk=2)
    dynamic, static, drawn, mesh, *rest = calls[0]
    jaxpr = jax.make_jaxpr(lambda d, w: _engine._chunk(d, static, w, mesh, *rest))(
        dynamic, drawn
    )
    primitives = set()

    def collect(j):
        for eqn in j.eqns:
            primitives.add(eqn.primitive.name)
            for sub in jex.core.jaxprs_in_params(eqn.params):
                collect(sub)

    collect(jaxpr.jaxpr)
    assert "add" in primitives  # the walk reached the solve
    assert not primitives & {"threefry2x32", "random_bits", "random_fold_in", "random_split"}


def test_batch_equals_loop_of_simulations(batch, paper_loop):
    """Every member against its own `phadapt.simulate` with the same solver settings."""
    system, adaptive = paper_loop
    assert np.all(batch.succeeded)
    for i in range(N):
        sol = phadapt.simulate(
            system.with_real(batch.params_real[i]),
            adaptive,
            q0=batch.q0[i],
            p0=batch.p0[i],
            t1=T1,
            num_save=NUM_SAVE,
            options=phadapt.solver_options("batch"),
        )
        norm = np.linalg.norm(np.asarray(sol.qbar), axis=1)
        close = dict(rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(batch.qbar_final[i], sol.qbar[-1], **close)
        np.testing.assert_allclose(batch.qbar_max[i], norm.max(), **close)
        np.testing.assert_allclose(batch.ise[i], sol.ise[-1], **close)
        np.testing.assert_allclose(batch.ybar_l2_squared[i], sol.ybar_l2_squared[-1], **close)
        np.testing.assert_allclose(batch.estimates_final[i], sol.estimates[-1], **close)
        np.testing.assert_allclose(batch.l2_bound[i], sol.l2_bound, **close)
        np.testing.assert_allclose(
            batch.settling_time[i],
            reference_settling_time(np.asarray(sol.ts), norm, batch.settle_tol),
            **close,
        )
        assert int(batch.num_steps[i]) == int(sol.num_steps)
        if i in (1, 6):
            j = list(batch.trajectory_indices).index(i)
            np.testing.assert_allclose(batch.trajectories.q[j], sol.q, **close)


def test_l2_bound_45_holds_for_every_member(batch, paper):
    """int ||ybar||^2 <= H(0) / lambda_min(D + Kd), with H(0) of eq. (36) by hand."""
    system = paper[0]
    kp, ka = np.diag([20.0, 20.0]), np.diag([3.0, 3.0, 10.0, 10.0])
    for i in range(N):
        th = batch.params_real[i]
        mass = mass_2r(batch.q0[i], th[0], th[1])
        pbar = batch.p0[i] - mass @ np.ones(2)  # qd'(0) = (1, 1)
        zbar = 0.0 - (th - np.asarray(system.nominal))
        h0 = 0.5 * pbar @ np.linalg.solve(mass, pbar) + 0.5 * batch.q0[i] @ kp @ batch.q0[i]
        h0 += 0.5 * zbar @ np.linalg.solve(ka, zbar)
        bound = h0 / (10.0 + min(th[2], th[3]))  # D + Kd = diag(d1 + 10, d2 + 10)
        np.testing.assert_allclose(batch.l2_bound[i], bound, rtol=1e-10)
        assert batch.ybar_l2_squared[i] <= bound
        assert batch.ybar_l2_squared[i] > 0.1 * bound  # not vacuous
    assert batch.summary()["l2_bound_violations"] == 0
    assert np.max(batch.energy_residual) < 1e-5 * np.max(batch.lyapunov_initial)


def test_chunked_equals_unchunked_and_compiles_once(batch, adaptive):
    before = eqx.debug.get_num_traces(_traced_chunk)
    chunked = run(adaptive, chunk=3)  # 3 + 3 + 2 (padded to 3)
    assert eqx.debug.get_num_traces(_traced_chunk) == before + 1
    for name in ("q0", "p0", "params_real", "status", "num_steps", "ise", "settling_time"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(batch, name), rtol=1e-12)
    np.testing.assert_allclose(chunked.estimates_final, batch.estimates_final, rtol=1e-11)
    # A longer run with the same chunk shape reuses the compiled code; its first 8
    # members are the same draws.
    longer = run(adaptive, n=11, chunk=3)
    assert eqx.debug.get_num_traces(_traced_chunk) == before + 1
    np.testing.assert_allclose(longer.ise[:N], batch.ise, rtol=1e-12)


def test_another_sampler_reuses_the_compiled_chunk(batch, adaptive):
    """The chunk takes the members' draws, not the sampler: a run of the same shape with
    another kind of sampler traces only its draws."""
    before = eqx.debug.get_num_traces(_traced_chunk)
    radial = run(
        adaptive, chunk=N, sampler=phadapt.paper.RadialSampler(jnp.asarray([0.2, 0.4]), 4, "p")
    )
    assert eqx.debug.get_num_traces(_traced_chunk) == before
    np.testing.assert_allclose(np.linalg.norm(radial.q0, axis=1), [0.2] * 4 + [0.4] * 4)
    assert np.all(radial.succeeded) and not np.allclose(radial.ise, batch.ise)


@pytest.mark.slow
def test_four_devices_equal_one(batch, tmp_path):
    script = textwrap.dedent(
        f"""
        import jax, numpy as np, phadapt
        assert len(jax.devices()) == 4, jax.devices()
        system = phadapt.planar_2r()
        ctrl = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
        res = phadapt.monte_carlo(
            system, ctrl, {N}, key=jax.random.key(7), t1={T1}, num_save={NUM_SAVE}, progress=False,
            sampler=phadapt.UniformSampler(**{SPREADS!r}, velocity="ybar"), chunk=6,
        )
        assert res.info["devices"] == 4 and res.info["chunk"] == 8, res.info
        np.savez({str(tmp_path / "four.npz")!r}, ise=res.ise, q0=res.q0,
                 settling_time=res.settling_time, estimates_final=res.estimates_final,
                 num_steps=res.num_steps)
        """
    )
    flags = os.environ.get("XLA_FLAGS", "")
    env = {**os.environ, "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=4"}
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    four = np.load(tmp_path / "four.npz")
    for name in ("q0", "num_steps", "ise", "settling_time", "estimates_final"):
        np.testing.assert_allclose(four[name], getattr(batch, name), rtol=1e-11)


def test_failed_members_flagged_and_excluded(batch, adaptive):
    """Member 2 gets a NaN input; member 5 a 200x larger momentum, so that it needs ~10x
    more steps than the step budget (twice what any member of `batch` needed) allows."""
    inner = phadapt.UniformSampler(**SPREADS, velocity="ybar")

    def sampler(key, index, system, controller):
        sample = inner(key, index, system, controller)
        sample = eqx.tree_at(
            lambda s: s.p0, sample, jnp.where(index == 5, 200.0, 1.0) * sample.p0
        )
        return eqx.tree_at(lambda s: s.q0, sample, jnp.where(index == 2, jnp.nan, sample.q0))

    options = phadapt.solver_options(max_steps=2 * int(np.max(batch.num_steps)))
    res = run(adaptive, chunk=N, sampler=sampler, options=options)
    assert res.status[2] == phadapt.Status.NON_FINITE and np.isnan(res.q0[2]).all()
    assert res.status[5] == phadapt.Status.MAX_STEPS_REACHED
    np.testing.assert_allclose(res.p0[5], 200.0 * batch.p0[5], rtol=1e-12)
    ok = res.succeeded
    assert np.flatnonzero(~ok).tolist() == [2, 5]
    # The other members are unchanged by their failing neighbours.
    np.testing.assert_allclose(res.ise[ok], batch.ise[ok], rtol=1e-12)

    summary = res.summary()
    assert summary["n_failed"] == 2
    assert summary["failures_by_status"] == {
        "MAX_STEPS_REACHED": 1,
        "SOLVER_FAILURE": 0,
        "NON_FINITE": 1,
        "DIVERGED": 0,
    }
    listed = {m["index"]: m for m in summary["failed_members"]}
    assert sorted(listed) == [2, 5] and listed[2]["status"] == "NON_FINITE"
    np.testing.assert_allclose(listed[5]["p0"], res.p0[5])
    assert listed[5]["params_real"]["d1"] == res.params_real[5, 2]
    # Statistics only over the successful members.
    for name in ("ise", "settling_time", "qbar_max"):
        assert summary["percentiles"][name] == percentiles(getattr(res, name)[ok])
    assert summary["percentiles"]["ise"]["max"] == pytest.approx(np.max(batch.ise[ok]))
    assert json.loads(json.dumps(summary, allow_nan=False)) == summary


@pytest.mark.slow
def test_cli_writes_results(tmp_path, batch):
    """`phadapt montecarlo` with the fixture's distribution: same draws, same numbers."""
    from phadapt.cli import main

    args = ["montecarlo", "--out", str(tmp_path), "--n", str(N), "--seed", "7"]
    args += ["--t1", str(T1), "--num-save", str(NUM_SAVE), "--chunk", str(N)]
    args += ["--q0-spread", "0.6", "--param-spread", "0.4", "--ybar0-spread", "0.5"]
    args += ["--compare-n", "3", "--no-progress"]
    assert main(args) == 0
    data = np.load(tmp_path / "results.npz")
    expected = {"q0", "p0", "params_real", "qbar_final", "estimates_final", "ise"}
    expected |= {"settling_time", "ybar_l2_squared", "l2_bound", "status"}
    assert expected <= set(data.files)
    assert list(data["parameter_names"]) == ["m1", "m2", "d1", "d2"]
    for name in expected:
        np.testing.assert_allclose(data[name], getattr(batch, name), rtol=1e-12)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n"] == N and summary["n_failed"] == 0
    assert summary["percentiles"]["ise"] == percentiles(batch.ise)
    assert summary["comparison"]["n"] == 3
    assert summary["comparison"]["controller_law"] == "nominal"
    assert summary["trajectories_per_second"] > 0
    for name in ("envelope.png", "settling_time.png", "estimates.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_sec5_sweep_inputs_and_members(paper_loop):
    system, adaptive = paper_loop
    radii = (0.0, 0.4)
    sweep = phadapt.paper.initial_error_sweep(
        system, adaptive, radii, num_directions=3, t1=T1, num_save=NUM_SAVE
    )
    res = sweep.result
    np.testing.assert_allclose(np.linalg.norm(res.q0, axis=1), np.repeat(radii, 3), atol=1e-15)
    assert np.all(res.p0 == 0.0) and np.all(res.params_real == np.asarray([1.0, 1.0, 1.0, 1.0]))
    np.testing.assert_allclose(sweep.stats["ise"][1, 1], np.median(res.ise[3:]), rtol=1e-12)
    sol = phadapt.simulate(
        system,
        adaptive,
        q0=res.q0[4],
        t1=T1,
        num_save=NUM_SAVE,
        options=phadapt.solver_options("batch"),
    )
    np.testing.assert_allclose(res.ise[4], sol.ise[-1], rtol=1e-9)
    finding = phadapt.paper.sec5_finding(sweep)
    assert finding["verdict"] in ("confirmed", "refuted", "mixed")
    assert finding["ise_median"][1] == pytest.approx(sweep.stats["ise"][1, 1])


def test_cli_passes_batching_through(tmp_path, monkeypatch):
    """`phadapt montecarlo --batching shared-step` reaches `monte_carlo`; bad values are
    refused by the parser."""
    from phadapt.cli import main

    seen = {}

    class Stop(Exception):
        pass

    def fake(system, controller, n, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(phadapt, "monte_carlo", fake)
    with pytest.raises(Stop):
        main(["montecarlo", "--out", str(tmp_path), "--batching", "shared-step"])
    assert seen["batching"] == "shared-step"
    with pytest.raises(SystemExit):
        main(["montecarlo", "--out", str(tmp_path), "--batching", "lanes"])


@pytest.mark.slow
def test_strategy_objects_give_the_numbers_of_the_names(batch, adaptive):
    """Each batching object gives the numbers of the name that means it: ``None`` and
    ``"per-member"`` are `automatic_batching`'s `OwnSteps` (bitwise), ``"shared-step"``
    is `SharedStep()` (bitwise), and `Vmapped` takes the own steps' steps (to rounding)."""
    from phadapt import OwnSteps, SharedStep, Vmapped

    def assert_equal(a, b):
        for name in ("ise", "qbar_final", "num_steps", "status", "estimates_final"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)

    own = OwnSteps(otherwise=Vmapped(unroll_stages=False))  # 8 x 3 s: stages rolled
    assert_equal(run(adaptive, chunk=N, batching=own), batch)
    assert_equal(run(adaptive, chunk=N, batching="per-member"), batch)
    shared = run(adaptive, chunk=N, batching=SharedStep())
    assert_equal(run(adaptive, chunk=N, batching="shared-step"), shared)
    assert shared.info["batching"] == "shared-step" and batch.info["batching"] == "per-member"
    vmapped = run(adaptive, chunk=N, batching=Vmapped(unroll_stages=False))
    assert vmapped.info["batching"] == "per-member"
    np.testing.assert_array_equal(vmapped.num_steps, batch.num_steps)
    for name in ("ise", "qbar_final", "estimates_final"):
        np.testing.assert_allclose(
            getattr(vmapped, name), getattr(batch, name), rtol=1e-9, atol=1e-12, err_msg=name
        )


def test_automatic_batching_is_the_documented_choice(paper):
    """Own steps where the options allow and there is no deployment (their fallback's
    stages unrolled from `UNROLL_MIN_MEMBER_SECONDS`), else the vmapped solve; wrong
    strategies are refused before anything compiles."""
    from phadapt import OwnSteps, SharedStep, Vmapped, automatic_batching
    from phadapt._sim._batching import UNROLL_MIN_MEMBER_SECONDS

    assert UNROLL_MIN_MEMBER_SECONDS == 8192 * 40.0
    batch = phadapt.solver_options("batch")
    probed = phadapt.solver_options("batch", dt0=None)
    fixed = phadapt.solver_options(fixed_step=0.01)
    deployment = phadapt.Deployment(sample_rate=100.0)
    assert automatic_batching(batch, None, 1024, 40.0) == OwnSteps(
        otherwise=Vmapped(unroll_stages=False)
    )
    assert automatic_batching(batch, None, 8192, 40.0) == OwnSteps(
        otherwise=Vmapped(unroll_stages=True)
    )
    assert automatic_batching(probed, None, 8191, 40.0) == Vmapped(unroll_stages=False)
    assert automatic_batching(fixed, None, 16384, 20.0) == Vmapped(unroll_stages=True)
    assert automatic_batching(batch, deployment, 64, 40.0) == Vmapped(unroll_stages=False)
    once = automatic_batching(batch, None, 64, 40.0, compile_once=True)
    assert once == OwnSteps(otherwise=Vmapped(False, compile_once=True), compile_once=True)
    system, gains, trajectory = paper
    law = phadapt.NominalTracking(system, trajectory, gains)
    for batching, match in (
        ("lanes", "batching"),
        (object(), "batching"),
        (OwnSteps(), "OwnSteps needs"),
    ):
        options = probed if isinstance(batching, OwnSteps) else None
        with pytest.raises(ValueError, match=match):
            phadapt.monte_carlo(system, law, 4, batching=batching, options=options)
    with pytest.raises(ValueError, match="deployment"):
        phadapt.monte_carlo(system, law, 4, batching=SharedStep(), deployment=deployment)
    with pytest.raises(ValueError, match="members_per_loop"):
        OwnSteps(members_per_loop=0)


def test_bad_sampler_members_are_flagged_not_averaged(paper_loop):
    """A sampler that returns NaN for some members: those are flagged NON_FINITE and the
    statistics (over the others) stay finite; a sampler of the wrong shape is refused."""
    system, controller = paper_loop
    options = phadapt.solver_options("batch", max_steps=400)
    base = phadapt.UniformSampler()

    def nan_sometimes(key, index, system, controller):
        s = base(key, index, system, controller)
        bad = index % 2 == 1
        return phadapt.Sample(jnp.where(bad, jnp.nan, s.q0), s.p0, s.theta)

    res = phadapt.monte_carlo(
        system,
        controller,
        4,
        sampler=nan_sometimes,
        t1=0.5,
        num_save=5,
        options=options,
        progress=False,
    )
    assert list(res.status[1::2]) == [phadapt.Status.NON_FINITE] * 2
    summary = res.summary()
    assert summary["n_failed"] == 2
    for stats in summary["percentiles"].values():
        assert all(v is None or np.isfinite(v) for v in stats.values())

    def wrong_shape(key, index, system, controller):
        return phadapt.Sample(jnp.zeros(3), jnp.zeros(2), system.real)

    with pytest.raises(ValueError, match="sampler"):
        phadapt.monte_carlo(system, controller, 2, sampler=wrong_shape, t1=0.5, num_save=5)


def test_envelope_of_failed_runs_says_so(paper_loop):
    """A run with no successful member is named in the legend, not drawn as NaN; the
    others are drawn as usual."""
    import equinox as eqx

    from phadapt.plot import plot_envelope

    system, controller = paper_loop
    ok = phadapt.monte_carlo(system, controller, 3, t1=1.0, num_save=5, progress=False)
    failed = eqx.tree_at(lambda r: r.metrics.status, ok, np.full_like(ok.status, 1))
    assert not failed.succeeded.any() and ok.succeeded.all()
    for results, drawn in (({"a": failed}, 0), ({"a": ok, "b": failed}, 1)):
        fig = plot_envelope(results)
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any(lab.endswith("all 3 members failed") for lab in labels)
        assert sum(lab.endswith("median (n=3)") for lab in labels) == drawn
        assert np.isfinite(ax.get_ylim()).all() and ax.get_ylim()[0] < ax.get_ylim()[1]


def test_the_comparison_starts_once_the_main_run_has_traced_and_lowered(paper_loop):
    """`monte_carlo(traced=event)` sets it once the main thread has traced and lowered its
    first chunk (not during the trace, and not only when the run ends); `_Alongside`
    starts its work only then, and a comparison stopped before it started returns at
    once, never running."""
    import threading

    import jax

    import phadapt._batch._engine as engine
    from phadapt.cli._montecarlo import _Alongside

    system, law = paper_loop
    event, seen = threading.Event(), []
    original = engine._chunk

    def chunk(*args, **kwargs):
        seen.append(("tracing", event.is_set()))
        out = original(*args, **kwargs)
        seen.append(("traced", event.is_set()))
        return out

    def lowered(name, duration, **kwargs):  # called after the engine's own listener
        if name == engine.LOWERED_EVENT and threading.current_thread() is main:
            seen.append(("lowered", event.is_set()))

    main = threading.current_thread()
    started = []
    alongside = _Alongside(event, lambda stop: started.append(len(seen)) or "done")
    jax.monitoring.register_event_duration_secs_listener(lowered)
    try:
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(engine, "_chunk_jit", engine.host_checked_jit(chunk))
            phadapt.monte_carlo(
                system, law, 2, t1=0.2, num_save=3, progress=False, traced=event
            )
            assert event.is_set()
    finally:
        jax.monitoring.unregister_event_duration_listener(lowered)
    # Programs lowered while the chunk traces do not count; the chunk's own lowering,
    # right after its trace, sets the event.
    events = seen[seen.index(("tracing", False)) :]
    traced = events.index(("traced", False))
    assert all(entry == ("lowered", False) for entry in events[1:traced])
    assert events[traced + 1] == ("lowered", True)
    assert alongside.result() == "done" and started[0] >= 2

    never = []
    stopped = _Alongside(threading.Event(), lambda stop: never.append(1))
    stopped.stop()
    with pytest.raises(engine.Stopped):
        stopped.result()
    assert never == []
