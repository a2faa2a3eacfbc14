# ruff: noqa: E402
"""The benchmark runner: phadapt against a scipy loop and hand-written numba, side by side.

    python benchmarks/run.py --quick          # ~3 minutes on 2 cores
    python benchmarks/run.py                  # the full set (N = 16384, k = 16, 100k memory)

Writes ``results.json``, ``results.md`` (the table of the README) and ``scaling.png`` to
``--out`` (default ``benchmarks/results``). Every timing is the minimum over repeats,
each method timed in the same process, so ratios survive a noisy shared machine.

The case is the paper's (2R arm, adaptive law (33)-(34), 40 s, all 8 states): members are
drawn by phadapt's default Monte Carlo sampler (``qbar(0)`` within +-0.5 rad, real
parameters within +-20 %), and the same members go to every method. Each method's final
state is checked against a tight reference (scipy DOP853, rtol = atol = 1e-12, on the
hand-written right-hand side): all must be within 1e-6.

phadapt is timed as a user gets it: its public entry points with their defaults and the
configuration ``import phadapt`` sets (one host device per core, as numba uses one thread
per core; no Eigen pool; phadapt/_devices.py), no flags of the runner's own. The same
command records GPU numbers on a CUDA machine.
"""

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import equinox as eqx
import jax
import jax.numpy as jnp
import numba_rk4
import scipy_loop
from scipy.integrate import solve_ivp

import phadapt
from phadapt._io import save_figure, write_text

T1 = 40.0
NUM_SAVE = 41
RTOL, ATOL = 1e-6, 1e-8  # phadapt's Tsit5 + PID at the Monte Carlo defaults
RK4_STEP = 1.0 / 64.0  # the largest power-of-two step whose worst member is within 1e-6
ACCURACY = 1e-6


def best_of(fn, repeats):
    """``(min seconds, last output)`` over `repeats` calls of ``fn()``."""
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def paper_case():
    system = phadapt.planar_2r()
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    return system, controller


def members(system, controller, n, seed=0):
    """The first `n` members of ``monte_carlo(..., seed)``: ``x0 (n, 8)``, ``theta (n, 4)``."""
    key, sampler = jax.random.key(seed), phadapt.UniformSampler()
    draw = jax.vmap(lambda i: sampler(jax.random.fold_in(key, i), i, system, controller))
    sample = draw(jnp.arange(n))
    x0 = np.zeros((n, 8))
    x0[:, :2], x0[:, 2:4] = np.asarray(sample.q0), np.asarray(sample.p0)
    return x0, np.asarray(sample.theta)


def reference_finals(x0, theta, ts):
    th_nom, _, kp, kd, ka = numba_rk4.paper_arguments()
    finals = []
    for x, th in zip(x0, theta, strict=True):
        sol = solve_ivp(
            scipy_loop.rhs,
            (ts[0], ts[-1]),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
            args=(th_nom, th, kp, kd, ka),
        )
        finals.append(sol.y[:, -1])
    return np.stack(finals)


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


SAMPLE_RATE = 1000.0  # Hz: the sampled-data row (phadapt Deployment vs numba ZOH RK4)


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
        # The same run with the solver's stages unrolled, as a run past the Monte Carlo's
        # size threshold solves (its fastest continuous solve; like for like).
        from phadapt._batch import _montecarlo

        threshold = _montecarlo.UNROLL_MIN_MEMBER_SECONDS
        _montecarlo.UNROLL_MIN_MEMBER_SECONDS = 0.0
        try:
            return continuous()
        finally:
            _montecarlo.UNROLL_MIN_MEMBER_SECONDS = threshold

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


def shared_step_fn(system, controller, kind, ts):
    """`phadapt.solve_batch` on each device's share of the members (shard_map,
    as `monte_carlo` shards): final ``[q, p, zhat]`` and steps per member."""
    from jax.sharding import Mesh, PartitionSpec

    o = shared_options(kind)
    mesh = Mesh(np.asarray(jax.devices()), ("b",))

    def local(x0s, thetas):
        sol = phadapt.solve_batch(system, controller, x0s, jnp.asarray(ts), thetas, options=o)
        finals = jnp.concatenate([sol.q[:, -1], sol.p[:, -1], sol.zhat[:, -1]], axis=1)
        return finals, sol.num_steps, sol.status, sol.energy_residual

    spec = PartitionSpec("b")
    return jax.jit(
        jax.shard_map(local, mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
    )


def bench_shared(system, controller, x0, theta, ts, kind, sizes, repeats, n_check, chunk=1024):
    """``monte_carlo(..., batching="shared-step")`` (the same members as every method);
    the accuracy check solves the first members as their own shared-step batch (fewer
    members -> larger shared steps: the check is conservative)."""
    fixed = {} if kind is None else {"options": shared_options(kind)}
    rows = bench_phadapt(system, controller, sizes, repeats, batching="shared-step", **fixed)
    fn = shared_step_fn(system, controller, kind, ts)
    n = -(-n_check // len(jax.devices())) * len(jax.devices())
    state = jax.vmap(
        lambda x, th: phadapt.initial_state(system.with_real(th), controller, x[:2], x[2:4])
    )(jnp.asarray(x0[:n]), jnp.asarray(theta[:n]))
    finals, _, status, residual = fn(state, jnp.asarray(theta[:n]))
    for row in rows.values():
        row["accuracy_batch_ok"] = bool(np.all(np.asarray(status) == 0))
        row["max_energy_residual"] = float(np.max(np.abs(residual)))
    return rows, np.asarray(finals)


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
    import re
    import tempfile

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


class _Reordered(eqx.Module):
    """Member ``i`` of the run is member ``order[i]`` of the default sampler's stream."""

    order: jax.Array
    key: jax.Array
    base: phadapt.UniformSampler

    def __init__(self, order, seed=0):
        self.order, self.key = jnp.asarray(order), jax.random.key(seed)
        self.base = phadapt.UniformSampler()

    def __call__(self, key, index, system, controller):
        j = self.order[index]
        return self.base(jax.random.fold_in(self.key, j), j, system, controller)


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
    reordered = _Reordered(order)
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
    cost = phadapt.TuningCost(horizon=T1, rtol=RTOL, atol=ATOL)
    x0s = phadapt.sample_initial_states(system, controller, cost, n, jax.random.key(1))
    params = phadapt.PositiveGains.from_gains(controller.gains)

    def forward():
        return jax.block_until_ready(phadapt.batch_cost(params, system, controller, x0s, cost))

    def gradient():
        return jax.block_until_ready(
            phadapt.batch_cost_and_grad(params, system, controller, x0s, cost)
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


def chain_case(k, scale_ka=True):
    """The k-link chain with the paper's per-joint gains (kp 20, kd 10, ka 3 per mass,
    10 per damper) and ``q_d,i = sin t`` on every joint.

    With `scale_ka` the adaptation gains are multiplied by ``(2 / k)^3`` (1 at k = 2):
    the regressor (31) grows with the squared lever arms and the inertia of the chain,
    so the unscaled ka makes the estimates swing wildly (k = 16: a mass estimate of -40
    within 0.5 s) and the closed loop needs ~74x the steps of k = 2 (44,000 at k = 16,
    past ``max_steps``). Exponent 3 was the best of 2, 3, 4 at k = 8 in steps and final
    error (benchmarks/README.md).
    """
    system = phadapt.planar_chain(k)
    scale = (2.0 / k) ** 3 if scale_ka else 1.0
    gains = phadapt.Gains.diagonal(
        [20.0] * k, [10.0] * k, [3.0 * scale] * k + [10.0 * scale] * k
    )
    trajectory = phadapt.Sinusoid(np.ones(k), np.ones(k))
    return system, phadapt.AdaptivePH(system, trajectory, gains)


CHAIN_TIMEOUT_S = 1200


def bench_chain(ks, n, chunk, scale_ka=True):
    """One fresh process per k (`chain_row`) with a timeout, so that a stalled XLA:CPU
    run (k = 8 and 16 deadlocked in batched LAPACK before `solve_spd` stopped using it;
    benchmarks/README.md) would cost its row, not the whole runner."""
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


def environment():
    import diffrax
    import equinox
    import numba
    import scipy

    return {
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
        "diffrax": diffrax.__version__,
        "equinox": equinox.__version__,
        "numba": numba.__version__,
        "scipy": scipy.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "loadavg_at_start": os.getloadavg(),
    }


def run(quick: bool, sizes=None, only_main=False, variants=True):
    if sizes is None:
        sizes = [1, 64, 1024] if quick else [1, 64, 1024, 16384]
    repeats = 2 if quick else 3
    results = {
        "quick": quick,
        "environment": environment(),
        "case": {
            "system": "planar_2r (paper Sec. IV)",
            "controller": "AdaptivePH (33)-(34)",
            "t1": T1,
            "num_save": "phadapt: monte_carlo's default (401); numba and scipy: 41",
            "sampler": "phadapt UniformSampler defaults",
            "phadapt_solver": f"monte_carlo defaults: Tsit5 + PID rtol={RTOL} atol={ATOL} "
            "dt0=0.01 (float64)",
            "numba_solver": f"classical RK4, fixed step {RK4_STEP}",
            "scipy_solver": "solve_ivp RK45 rtol=1e-6 atol=1e-8",
        },
    }
    system, controller = paper_case()
    n_max = max(sizes)
    print(f"jax {jax.__version__} on {jax.devices()}; drawing {n_max} members", flush=True)
    x0, theta = members(system, controller, n_max)
    ts = np.linspace(0.0, T1, NUM_SAVE)
    n_check = 4 if quick else 8
    ref = reference_finals(x0[:n_check], theta[:n_check], ts)

    print("numba RK4 ...", flush=True)
    numba_rows, numba_ys, numba_info = bench_numba(x0, theta, sizes, repeats)
    numba_err = float(np.max(np.abs(numba_ys[:n_check, -1] - ref)))
    print("scipy loop ...", flush=True)
    scipy_row, scipy_ys = bench_scipy(x0, theta, 4 if quick else 16, ts)
    scipy_err = float(np.max(np.abs(scipy_ys[:n_check, -1] - ref)))
    print("phadapt ...", flush=True)
    ph_rows = bench_phadapt(system, controller, sizes, repeats)
    print("phadapt, 41 saves (numba's) ...", flush=True)
    ph41_rows = bench_phadapt(
        system, controller, [n for n in sizes if n >= 1024], repeats, num_save=NUM_SAVE
    )
    ph_final, ph_steps = phadapt_finals(system, controller, x0[:n_check], theta[:n_check], ts)
    ph_err = float(np.max(np.abs(ph_final - ref)))
    shared, shared_err = {}, {}
    for label, (desc, kind) in SHARED_VARIANTS.items():
        if kind is not None and not variants:
            continue
        print(f"{label} ...", flush=True)
        sizes_v = [n for n in sizes if n >= 1024] if kind is None else [1024]
        rows, finals = bench_shared(
            system, controller, x0, theta, ts, kind, sizes_v, repeats, n_check
        )
        for n, row in rows.items():
            row["vs_numba"] = row["per_trajectory_s"] / numba_rows[n]["per_trajectory_s"]
            row["vs_vmapped"] = row["per_trajectory_s"] / ph_rows[n]["per_trajectory_s"]
            print(
                f"  N={n}: {row['per_trajectory_s'] * 1e6:.0f} us/trajectory, "
                f"{row['vs_numba']:.2f}x numba, {row['vs_vmapped']:.2f}x vmapped",
                flush=True,
            )
        shared[label] = {"solver": desc, "rows": rows}
        shared_err[label] = float(np.max(np.abs(finals[:n_check] - ref)))
    results["accuracy"] = {
        "members_checked": n_check,
        "tolerance": ACCURACY,
        "max_final_error": {
            "phadapt": ph_err,
            "numba_rk4": numba_err,
            "scipy_rk45": scipy_err,
            **shared_err,
        },
    }
    results["shared_step"] = shared
    results["numba"] = {"rows": numba_rows, **numba_info}
    results["scipy"] = scipy_row
    results["phadapt"] = {"rows": ph_rows, "max_steps_checked_members": ph_steps}
    results["phadapt_41_saves"] = {"rows": ph41_rows}
    if not only_main:
        print("sampled-data (1 kHz) ...", flush=True)
        results["sampled"] = bench_sampled(system, controller, x0, theta, 1024, repeats)
    for n, row in [*ph_rows.items(), *ph41_rows.items()]:
        row["vs_numba"] = row["per_trajectory_s"] / numba_rows[n]["per_trajectory_s"]
        row["speedup_vs_scipy"] = scipy_row["per_trajectory_s"] / row["per_trajectory_s"]
        print(
            f"  N={n}: {row['per_trajectory_s'] * 1e6:.0f} us/trajectory, "
            f"{row['vs_numba']:.2f}x numba, {row['speedup_vs_scipy']:.0f}x faster than scipy",
            flush=True,
        )

    for v in shared.values():
        for row in v["rows"].values():
            row["speedup_vs_scipy"] = scipy_row["per_trajectory_s"] / row["per_trajectory_s"]
    if only_main:
        results["gradient"] = None
        results["chain"], results["chain_n"], results["memory"] = {}, 0, {}
        results["memory_shared_step"] = {}
        results["targets"] = targets(results)
        return results
    print("stragglers ...", flush=True)
    results["stragglers"] = bench_stragglers(system, controller, 2048 if quick else 8192, 2)
    print("the commands, cold and warm cache ...", flush=True)
    results["cli"] = bench_cli()
    print("gradient vs forward ...", flush=True)
    results["gradient"] = bench_gradient(system, controller, 32 if quick else 256, repeats)
    print("chain scaling ...", flush=True)
    results["chain_n"] = 16 if quick else 64
    results["chain"] = bench_chain(
        [2, 4] if quick else [2, 4, 8, 16], results["chain_n"], chunk=1024
    )
    print("peak memory ...", flush=True)
    results["memory"] = {
        str(n): measure_memory(n, 1024) for n in ([4096] if quick else [16384, 100_000])
    }
    results["memory_shared_step"] = {
        str(n): measure_memory(n, 1024, "shared-step") for n in ([4096] if quick else [100_000])
    }
    results["targets"] = targets(results)
    return results


def targets(r):
    """The targets of the speed issues, each from the row it names: the default path is
    `monte_carlo` with every default (per-member, 401 saves); "best" is the fastest row
    at N >= 1024 (any batching or save count)."""
    default = r["phadapt"]["rows"]
    big = [(f"default N={n}", row) for n, row in default.items() if n >= 1024]
    big += [(f"41 saves N={n}", row) for n, row in r["phadapt_41_saves"]["rows"].items()]
    big += [
        (f"{label} N={n}", row)
        for label, v in r.get("shared_step", {}).items()
        for n, row in v["rows"].items()
    ]
    best_name, best_row = min(big, key=lambda item: item[1]["vs_numba"])
    scipy_name, scipy_row = max(big, key=lambda item: item[1]["speedup_vs_scipy"])
    worst_default = max(
        (row["vs_numba"], n) for n, row in default.items() if n in (1024, 16384)
    )
    first = default[1024]["first_call_s"]
    mems = [
        m for key in ("memory", "memory_shared_step") for m in [r.get(key, {}).get("100000")]
    ]
    mems = [m for m in mems if m is not None]
    mem = max(mems, key=lambda m: m["peak_rss_gib"]) if mems else None
    grad = r["gradient"]["ratio"] if r["gradient"] else None
    warm = (r.get("cli") or {}).get("montecarlo warm", {}).get("solve_wall_s")
    return {
        "default_path_at_most_numba_at_N=1024_and_16384": {
            "value": worst_default[0],
            "met": worst_default[0] <= 1.0,
            "row": f"default N={worst_default[1]} (the slower of the two)",
        },
        "best_path_0.5x_numba_(goal)": {
            "value": best_row["vs_numba"],
            "met": best_row["vs_numba"] <= 0.5,
            "row": best_name,
        },
        "300x_faster_than_scipy": {
            "value": scipy_row["speedup_vs_scipy"],
            "met": scipy_row["speedup_vs_scipy"] >= 300.0,
            "row": scipy_name,
        },
        "first_call_under_5s": {"value": first, "met": first < 5.0, "row": "default N=1024"},
        "second_invocation_solve_wall_(warm_cache)": {
            "value": warm,
            "met": None if warm is None else warm < 5.0,
            "row": "phadapt montecarlo --n 1024, warm cache",
        },
        "gradient_under_3x_forward": {
            "value": grad,
            "met": None if grad is None else grad < 3.0,
        },
        "N=100000_under_1.2GiB": {
            "value": None if mem is None else mem["peak_rss_gib"],
            "met": None if mem is None else mem["peak_rss_gib"] < 1.2,
        },
    }


def markdown(r) -> str:
    env = r["environment"]
    lines = [
        f"jax {env['jax']}, diffrax {env['diffrax']}, numba {env['numba']}, scipy "
        f"{env['scipy']}; backend `{env['backend']}` ({len(env['devices'])} device(s)), "
        f"{env['cpu_count']} cores, load average at start {env['loadavg_at_start'][0]:.1f}"
        + (" (quick run)" if r["quick"] else ""),
        "",
        "| method | N | per trajectory | vs numba RK4 | speedup vs scipy loop |",
        "|---|---|---|---|---|",
    ]
    s = r["scipy"]
    lines.append(
        f"| scipy `solve_ivp` loop (RK45) | {s['n']} | {s['per_trajectory_s'] * 1e3:.1f} ms"
        f" | {s['per_trajectory_s'] / r['numba']['rows'][max(r['numba']['rows'])]['per_trajectory_s']:.0f}x | 1x |"
    )
    for n, row in r["numba"]["rows"].items():
        lines.append(
            f"| numba RK4, prange (hand-derived) | {n} | {row['per_trajectory_s'] * 1e6:.0f} us"
            f" | 1x | {s['per_trajectory_s'] / row['per_trajectory_s']:.0f}x |"
        )
    for label, key in (
        ("phadapt `monte_carlo`, every default (per-member, 401 saves)", "phadapt"),
        ("phadapt `monte_carlo`, 41 saves (as numba)", "phadapt_41_saves"),
    ):
        for n, row in r[key]["rows"].items():
            lines.append(
                f"| {label} | {n} | {row['per_trajectory_s'] * 1e6:.0f} us"
                f" | {row['vs_numba']:.2f}x | {row['speedup_vs_scipy']:.0f}x |"
            )
    for label, v in r.get("shared_step", {}).items():
        for n, row in v["rows"].items():
            lines.append(
                f"| {label} ({v['solver']}) | {n} | {row['per_trajectory_s'] * 1e6:.0f} us"
                f" | {row['vs_numba']:.2f}x | {row['speedup_vs_scipy']:.0f}x |"
            )
    acc = r["accuracy"]["max_final_error"]
    g = r["gradient"] or {"n": 0, "ratio": float("nan")}
    lines += [
        "",
        f"Final-state error vs DOP853 at 1e-12 (first {r['accuracy']['members_checked']} members): "
        + ", ".join(f"{k} {v:.1e}" for k, v in acc.items())
        + ".",
        f"phadapt first call at N=1024: {r['phadapt']['rows'][1024]['first_call_s']:.1f} s "
        f"(compile ~{r['phadapt']['rows'][1024]['compile_s']:.1f} s); numba compile "
        f"{r['numba']['compile_s']:.1f} s.",
        f"Gradient of the Monte Carlo cost (all gains, reverse mode, N={g['n']}): "
        f"{g['ratio']:.2f}x the forward solve.",
        "",
        "| command (fresh process) | cache | whole command | its solve (`wall`) |",
        "|---|---|---|---|",
    ]
    for name, row in (r.get("cli") or {}).items():
        command, cache = name.rsplit(" ", 1)
        solve = f"{row['solve_wall_s']:.1f} s" if "solve_wall_s" in row else ""
        lines.append(f"| `phadapt {command}` | {cache} | {row['command_s']:.1f} s | {solve} |")
    st = r.get("stragglers")
    if st:
        lines += [
            "",
            f"Stragglers (N = {st['n']}, {st['share']} members per device and chunk): steps "
            f"min/median/max {st['steps_min_median_max']}; idle member-steps "
            f"{st['idle_fraction_default']:.1%} in the default order, "
            f"{st['idle_fraction_sorted']:.1%} with members grouped by their own step count "
            f"(oracle); time {st['seconds_default']:.2f} s vs {st['seconds_sorted']:.2f} s "
            f"({st['saving']:+.1%}); rank correlation of steps with the initial error "
            f"{st['spearman_steps_vs_initial_error']:+.2f}.",
        ]
    lines += [
        "",
        f"| chain links k | per trajectory (N={r['chain_n']}) | compile | max steps "
        "| all succeeded | host devices |",
        "|---|---|---|---|---|---|",
    ]
    for k, row in r["chain"].items():
        if "per_trajectory_s" not in row:
            lines.append(f"| {k} | stalled: no result in {row['timed_out_s']} s | | | | "
                         f"{row['devices']} |")  # fmt: skip
            continue
        lines.append(
            f"| {k} | {row['per_trajectory_s'] * 1e3:.2f} ms | {row['compile_s']:.1f} s "
            f"| {row['max_steps_taken']} | {row['all_succeeded']} | {row['devices']} |"
        )
    lines += [
        "",
        "| N (chunk 1024) | batching | peak RSS | baseline RSS after import "
        "| peak after compiling (one chunk) | wall |",
        "|---|---|---|---|---|---|",
    ]
    for key in ("memory", "memory_shared_step"):
        for n, m in r.get(key, {}).items():
            lines.append(
                f"| {n} | {m.get('batching', 'per-member')} | {m['peak_rss_gib']:.2f} GiB "
                f"| {m['baseline_rss_gib']:.2f} GiB | {m.get('peak_after_compile_gib', 0):.2f} GiB "
                f"| {m['wall_s']:.0f} s |"
            )
    lines += ["", "| target | value | met | best row |", "|---|---|---|---|"]
    for name, t in r["targets"].items():
        value = "not measured" if t["value"] is None else f"{t['value']:.3g}"
        lines.append(f"| {name} | {value} | {t['met']} | {t.get('row', '')} |")
    return "\n".join(lines) + "\n"


def write_json(path, obj):
    """`obj` as JSON at `path`, written atomically (a stopped run leaves no half file)."""
    write_text(path, json.dumps(obj, indent=1, default=str))


def plot(r, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    curves = [("phadapt per-member", r["phadapt"]["rows"]), ("numba RK4", r["numba"]["rows"])]
    shared = r.get("shared_step", {}).get("phadapt shared-step (batch-last)")
    if shared:
        curves.append(("phadapt shared-step", shared["rows"]))
    for label, rows in curves:
        ns = sorted(rows)
        ax1.loglog(ns, [rows[n]["per_trajectory_s"] for n in ns], "o-", label=label)
    ax1.axhline(r["scipy"]["per_trajectory_s"], color="k", ls="--", label="scipy loop")
    ax1.set_xlabel("batch size N")
    ax1.set_ylabel("seconds per trajectory")
    ax1.set_title("2R adaptive, 40 s")
    ax1.legend()
    ks = sorted(k for k, row in r["chain"].items() if "per_trajectory_s" in row)
    ax2.loglog(ks, [r["chain"][k]["per_trajectory_s"] for k in ks], "o-")
    ax2.set_xticks(ks, [str(k) for k in ks])
    ax2.minorticks_off()
    ax2.set_xlabel("links k (planar chain)")
    ax2.set_ylabel("seconds per trajectory")
    ax2.set_title("phadapt, n-link chain")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def main(argv=None):
    parser = argparse.ArgumentParser(description="phadapt benchmarks")
    parser.add_argument("--quick", action="store_true", help="smaller sizes (~3 minutes)")
    parser.add_argument("--out", default=str(HERE / "results"))
    parser.add_argument("--sizes", type=int, nargs="+", help="batch sizes N (default by mode)")
    parser.add_argument(
        "--only-main",
        action="store_true",
        help="the main table only (no gradient, chain, memory)",
    )
    parser.add_argument(
        "--no-variants", action="store_true", help="skip the fixed-step shared-step rows"
    )
    parser.add_argument(
        "--chain-row", type=int, nargs=2, metavar=("K", "N"), help=argparse.SUPPRESS
    )
    parser.add_argument("--chunk", type=int, default=1024, help=argparse.SUPPRESS)
    parser.add_argument(
        "--sampled",
        type=int,
        metavar="N",
        help="only the sampled-data row at N members (1 kHz, 40 s); writes sampled.json",
    )
    parser.add_argument("--t1", type=float, default=T1, help=argparse.SUPPRESS)
    parser.add_argument("--paper-ka", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--only", choices=("panda",), help="run one section alone")
    parser.add_argument(
        "--panda",
        type=float,
        nargs=3,
        metavar=("N", "T1", "SCIPY_N"),
        default=(256, 40.0, 2),
        help="Panda section sizes",
    )
    args = parser.parse_args(argv)
    if args.only == "panda":  # benchmarks/panda.py
        import panda

        n, t1, scipy_n = args.panda
        row = panda.bench_panda(int(n), t1, int(scipy_n))
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "panda.json", row)
        print(json.dumps(row, indent=1))
        return
    if args.chain_row:  # one row of bench_chain, in its own process
        print(json.dumps(chain_row(*args.chain_row, args.chunk, not args.paper_ka)))
        return
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.sampled:
        system, controller = paper_case()
        x0, theta = members(system, controller, args.sampled)
        row = bench_sampled(system, controller, x0, theta, args.sampled, 4, args.t1)
        row["environment"] = environment()
        write_json(out / "sampled.json", row)
        print(json.dumps({k: v for k, v in row.items() if k != "environment"}, indent=1))
        return
    start = time.perf_counter()
    results = run(args.quick, args.sizes, args.only_main, not args.no_variants)
    results["wall_time_s"] = time.perf_counter() - start
    write_json(out / "results.json", results)
    write_text(out / "results.md", markdown(results))
    plot(results, out / "scaling.png")
    print(markdown(results))
    print(f"wrote {out} in {results['wall_time_s']:.0f} s")


if __name__ == "__main__":
    main()
