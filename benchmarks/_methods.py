"""How each method is timed: phadapt as a user calls it (the default per-member path, 41
saves, the shared step and its fixed-step variants, the 1 kHz sampled loop, the commands
in fresh processes, the gradient, the chain, peak memory) and its competitors (numba's
hand-written RK4 and its sampled twin, the scipy loop)."""

import json
import os
import re
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numba_rk4
import numpy as np
import scipy_loop
from _cases import Reordered, chain_case
from _common import ATOL, HERE, NUM_SAVE, RK4_STEP, RTOL, SAMPLE_RATE, T1, best_of

import phadapt


def bench_numba(x0, theta, sizes, repeats):
    th_nom, _, kp, kd, ka = numba_rk4.paper_arguments()
    steps = int(round(T1 / RK4_STEP))
    every = steps // (NUM_SAVE - 1)

    def run(n):
        return numba_rk4.rk4_batch(
            x0[:n], 0.0, RK4_STEP, steps, every, th_nom, theta[:n], kp, kd, ka
        )

    start = time.perf_counter()
    run(2)
    compile_s = time.perf_counter() - start
    rows = {}
    for n in sizes:
        seconds, ys = best_of(lambda n=n: run(n), repeats)
        rows[n] = {"seconds": seconds, "per_trajectory_s": seconds / n}
    rhs_calls = 4 * steps
    return rows, ys, {"compile_s": compile_s, "rhs_per_trajectory": rhs_calls, "step": RK4_STEP}


def bench_sampled(system, controller, x0, theta, n, repeats, t1=T1):
    """Per trajectory at ``N = n``: phadapt's sampled-data loop (`Deployment` at 1 kHz,
    ideal sensors, one RK4 plant step per sample, ``lax.scan`` on lanes), the continuous
    per-member solve (Tsit5 + PID) and numba's sampled twin (`numba_rk4.sampled_batch`),
    with their final-state gap (the two sampled loops compute the same thing); the
    minimum over `repeats` interleaved rounds of one call each."""
    th_nom, _, kp, kd, ka = numba_rk4.paper_arguments()
    h, samples = 1.0 / SAMPLE_RATE, int(round(t1 * SAMPLE_RATE))
    every = samples // (NUM_SAVE - 1)
    deployment = phadapt.Deployment(sample_rate=SAMPLE_RATE)
    common = dict(t1=t1, num_save=NUM_SAVE, chunk=n, progress=False)

    def sampled():
        return phadapt.monte_carlo(system, controller, n, deployment=deployment, **common)

    def continuous():
        return phadapt.monte_carlo(system, controller, n, options=options(), **common)

    def continuous_unrolled():
        # The same run, vmapped with the solver's stages unrolled (like for like).
        return phadapt.monte_carlo(
            system,
            controller,
            n,
            options=options(),
            batching=phadapt.Vmapped(unroll_stages=True),
            **common,
        )

    def numba_run():
        return numba_rk4.sampled_batch(
            x0[:n], 0.0, h, samples, every, th_nom, theta[:n], kp, kd, ka
        )

    row = {"n": n, "sample_rate_hz": SAMPLE_RATE, "t1": t1}
    runs = (
        ("sampled", sampled),
        ("continuous", continuous),
        ("continuous_unrolled", continuous_unrolled),
        ("numba", numba_run),
    )
    firsts = {}
    for name, fn in runs:
        start = time.perf_counter()
        fn()
        firsts[name] = time.perf_counter() - start
    # Rounds of one call each, interleaved, so that a change of the host's load moves
    # the four alike and their ratios less than back-to-back repeats would.
    best = dict.fromkeys(firsts, float("inf"))
    for _ in range(repeats):
        for name, fn in runs:
            seconds, row[name + "_out"] = best_of(fn, 1)
            best[name] = min(best[name], seconds)
    for name, seconds in best.items():
        row[name] = {
            "per_trajectory_s": seconds / n,
            "compile_s": max(firsts[name] - seconds, 0.0),
        }
    row["rounds"] = repeats
    gap = np.abs(
        row.pop("sampled_out").estimates_final - (th_nom + row.pop("numba_out")[:, -1, 4:])
    )
    row.pop("continuous_out")
    row.pop("continuous_unrolled_out")
    row["max_estimate_gap_vs_numba"] = float(np.max(gap))
    row["vs_continuous"] = (
        row["sampled"]["per_trajectory_s"] / row["continuous"]["per_trajectory_s"]
    )
    row["vs_continuous_unrolled"] = (
        row["sampled"]["per_trajectory_s"] / row["continuous_unrolled"]["per_trajectory_s"]
    )
    row["vs_numba"] = row["sampled"]["per_trajectory_s"] / row["numba"]["per_trajectory_s"]
    return row


def bench_scipy(x0, theta, n, ts):
    th_nom, _, kp, kd, ka = numba_rk4.paper_arguments()
    start = time.perf_counter()
    ys, nfev = scipy_loop.solve_loop(x0[:n], theta[:n], ts, th_nom, kp, kd, ka)
    seconds = time.perf_counter() - start
    return {"n": n, "seconds": seconds, "per_trajectory_s": seconds / n, "nfev": nfev}, ys


def options():
    """`monte_carlo`'s own default (the ``"batch"`` job: Tsit5 + PID at RTOL, ATOL)."""
    return phadapt.solver_options("batch")


def bench_phadapt(system, controller, sizes, repeats, **overrides):
    """``phadapt.monte_carlo(system, controller, n)`` with its defaults (Tsit5 + PID at
    the Monte Carlo tolerances, 401 saves over 40 s, chunks of 1024 over every device)
    except `overrides`, per trajectory at each size; the first call apart (trace +
    compile + run)."""
    rows = {}
    for n in sizes:

        def run(n=n):
            return phadapt.monte_carlo(system, controller, n, progress=False, **overrides)

        start = time.perf_counter()
        result = run()
        first = time.perf_counter() - start
        seconds, result = best_of(run, repeats if n < 16384 else 1)
        rows[n] = {
            "seconds": seconds,
            "per_trajectory_s": seconds / n,
            "first_call_s": first,
            "compile_s": max(first - seconds, 0.0),
            "max_steps_taken": int(np.max(result.num_steps)),
            "median_steps": float(np.median(result.num_steps)),
            "all_succeeded": bool(np.all(result.succeeded)),
            "devices": result.info["devices"],
        }
    return rows


SHARED_VARIANTS = {
    "phadapt shared-step (batch-last)": ("Tsit5+PID, worst-member RMS", None),
    "phadapt shared-step (batch-last), RK4 fixed": ("classical RK4, h = 1/64", "rk4"),
    "phadapt shared-step (batch-last), Tsit5 fixed": ("Tsit5, h = 1/64", "tsit5"),
}


def shared_options(kind):
    import diffrax

    if kind is None:
        return options()
    solver = phadapt.ClassicalRK4() if kind == "rk4" else diffrax.Tsit5()
    return phadapt.solver_options(solver=solver, fixed_step=RK4_STEP)


def bench_shared(system, controller, x0, theta, ts, kind, sizes, repeats, n_check, chunk=1024):
    """``monte_carlo(..., batching=phadapt.SharedStep())`` (the same members as every
    method); the accuracy check solves the first members as their own shared-step batch
    (fewer members -> larger shared steps: the check is conservative). Its finals are
    ``q`` and ``zhat`` (a Monte Carlo keeps no final momentum): NaN in the ``p`` columns."""
    fixed = {} if kind is None else {"options": shared_options(kind)}
    batching = phadapt.SharedStep()
    rows = bench_phadapt(system, controller, sizes, repeats, batching=batching, **fixed)
    n = -(-n_check // len(jax.devices())) * len(jax.devices())
    check = phadapt.monte_carlo(
        system,
        controller,
        n,
        ts=ts,
        chunk=n,
        batching=batching,
        progress=False,
        **fixed,
    )
    k = system.dof
    q_final = np.asarray(check.qbar_final) + np.asarray(controller.trajectory(ts[-1]))
    zhat_final = np.asarray(check.estimates_final) - np.asarray(system.nominal)
    finals = np.concatenate([q_final, np.full((n, k), np.nan), zhat_final], axis=1)
    for row in rows.values():
        row["accuracy_batch_ok"] = bool(np.all(check.succeeded))
        row["max_energy_residual"] = float(np.max(np.abs(check.energy_residual)))
    return rows, finals


def phadapt_finals(system, controller, x0, theta, ts):
    """The same solves as in the Monte Carlo, for the accuracy check."""
    o = options()

    def one(x, th):
        plant = system.with_real(th)
        state = phadapt.initial_state(plant, controller, x[:2], x[2:4])
        sol = phadapt.solve(plant, controller, state, ts, options=o)
        return jnp.concatenate([sol.q[-1], sol.p[-1], sol.zhat[-1]]), sol.num_steps

    finals, steps = jax.jit(jax.vmap(one))(jnp.asarray(x0), jnp.asarray(theta))
    return np.asarray(finals), int(np.max(steps))


def bench_cli(n=1024):
    """The commands a user types, as a user gets them (fresh processes): ``phadapt
    montecarlo --n N --compare-n 0`` and ``phadapt reproduce``, each first with an empty
    persistent compilation cache (cold) and then again from it (warm). Reports the whole
    command's wall time, and for montecarlo its own ``wall`` line (trace + compile + solve,
    no import or figures)."""
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "PHADAPT_CACHE_DIR": os.path.join(tmp, "cache")}
        commands = {
            "montecarlo": ["montecarlo", "--n", str(n), "--compare-n", "0", "--no-progress"],
            "reproduce": ["reproduce"],
        }
        for name, args in commands.items():
            for run in ("cold", "warm"):
                out = os.path.join(tmp, f"{name}-{run}")
                start = time.perf_counter()
                proc = subprocess.run(
                    [sys.executable, "-m", "phadapt", *args, "--out", out],
                    capture_output=True,
                    text=True,
                    env=env,
                )
                wall = time.perf_counter() - start
                row = {"command_s": wall, "ok": proc.returncode == 0}
                solve = re.search(r"wall ([0-9.]+) s", proc.stdout)
                if solve:
                    row["solve_wall_s"] = float(solve.group(1))
                rows[f"{name} {run}"] = row
                print(f"  phadapt {name} ({run} cache): {row}", flush=True)
    return rows


def bench_stragglers(system, controller, n, repeats):
    """Straggler cost of the per-member path: under vmap every member of a device's share
    of a chunk steps until the slowest is done (jax issue 2586). Measures the spread of
    step counts per share in a default run and the idle fraction it implies, then the
    same members reordered by their step count (an oracle grouping: the best any
    ordering by expected difficulty could do), timed side by side."""
    devices = len(jax.devices())
    chunk = 1024
    share = chunk // devices

    def run(sampler=None):
        return phadapt.monte_carlo(
            system, controller, n, chunk=chunk, progress=False, sampler=sampler
        )

    base = run()
    steps = np.asarray(base.num_steps)

    def idle(order):
        grouped = steps[order].reshape(-1, share)
        return 1.0 - grouped.sum() / (grouped.max(axis=1).sum() * share)

    order = np.argsort(steps, kind="stable")
    reordered = Reordered(order)
    run(reordered)  # compile
    t_default, _ = best_of(run, repeats)
    t_sorted, sorted_result = best_of(lambda: run(reordered), repeats)
    same = np.array_equal(np.asarray(sorted_result.num_steps), steps[order])
    qbar0 = np.asarray(base.qbar_norm)[:, 0]
    corr = float(
        np.corrcoef(np.argsort(np.argsort(qbar0)), np.argsort(np.argsort(steps)))[0, 1]
    )
    row = {
        "n": n,
        "share": share,
        "steps_min_median_max": [int(steps.min()), float(np.median(steps)), int(steps.max())],
        "idle_fraction_default": float(idle(np.arange(n))),
        "idle_fraction_sorted": float(idle(order)),
        "seconds_default": t_default,
        "seconds_sorted": t_sorted,
        "saving": 1.0 - t_sorted / t_default,
        "same_members": bool(same),
        "spearman_steps_vs_initial_error": corr,
    }
    print(f"  stragglers: {row}", flush=True)
    return row


def bench_gradient(system, controller, n, repeats):
    """Forward Monte Carlo cost against its reverse-mode gradient in all gains."""
    cost = phadapt.TuningCost(horizon=T1)
    options = phadapt.solver_options("tuning", rtol=RTOL, atol=ATOL)
    x0s = phadapt.sample_initial_states(system, controller, cost, n, jax.random.key(1))
    params = phadapt.PositiveGains.from_gains(controller.gains)

    def forward():
        return jax.block_until_ready(
            phadapt.batch_cost(params, system, controller, x0s, cost, options=options)
        )

    def gradient():
        return jax.block_until_ready(
            phadapt.batch_cost_and_grad(params, system, controller, x0s, cost, options=options)
        )

    timings = {}
    for name, fn in (("forward", forward), ("value_and_grad", gradient)):
        start = time.perf_counter()
        fn()
        first = time.perf_counter() - start
        seconds, _ = best_of(fn, repeats)
        timings[name] = {"seconds": seconds, "compile_s": max(first - seconds, 0.0)}
    timings["n"] = n
    timings["ratio"] = timings["value_and_grad"]["seconds"] / timings["forward"]["seconds"]
    return timings


CHAIN_TIMEOUT_S = 1200


def bench_chain(ks, n, chunk, scale_ka=True):
    """One fresh process per k (`chain_row`) with a timeout, so that a stalled XLA:CPU
    run (k = 8 and 16 deadlocked in batched LAPACK before `solve_spd` stopped using it;
    benchmarks/NOTES.md) would cost its row, not the whole runner."""
    rows = {}
    for k in ks:
        command = [sys.executable, str(HERE / "run.py"), "--chain-row", str(k), str(n)]
        command += ["--chunk", str(chunk)] + ([] if scale_ka else ["--paper-ka"])
        try:
            out = subprocess.run(
                command, capture_output=True, text=True, timeout=CHAIN_TIMEOUT_S
            )
            row = json.loads(out.stdout.strip().splitlines()[-1])
        except subprocess.TimeoutExpired:
            row = {"timed_out_s": CHAIN_TIMEOUT_S}
        row["devices"] = len(jax.devices())
        rows[k] = row
        print(f"  chain k={k}: {row}", flush=True)
    return rows


def chain_row(k, n, chunk, scale_ka=True):
    system, controller = chain_case(k, scale_ka)
    row = bench_phadapt(system, controller, [n], 1, chunk=chunk, num_save=NUM_SAVE)[n]
    row["ka_scale"] = (2.0 / k) ** 3 if scale_ka else 1.0
    return row


def measure_memory(n, chunk, batching="per-member"):
    out = subprocess.run(
        [
            sys.executable,
            str(HERE / "memory.py"),
            *("--n", str(n), "--chunk", str(chunk), "--batching", batching),
        ],
        capture_output=True,
        text=True,
        check=True,
        env=os.environ.copy(),
    ).stdout
    return json.loads(out.strip().splitlines()[-1])
