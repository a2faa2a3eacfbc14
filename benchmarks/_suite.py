"""The full run: every row of the paper's case in order, on the same members, into one
results dict (`run`)."""

import jax
import numpy as np
from _cases import members, paper_case, reference_finals
from _common import ACCURACY, ATOL, NUM_SAVE, RK4_STEP, RTOL, T1, environment
from _methods import (
    SHARED_VARIANTS,
    bench_chain,
    bench_cli,
    bench_gradient,
    bench_numba,
    bench_phadapt,
    bench_sampled,
    bench_scipy,
    bench_shared,
    bench_stragglers,
    measure_memory,
    phadapt_finals,
)
from _report import targets


def run(quick: bool, sizes=None, only_main=False, variants=True):
    """Every row at the sizes of `quick` (or `sizes`); `only_main` stops after the main
    table, `variants` adds the fixed-step shared-step rows."""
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
        shared_err[label] = float(np.nanmax(np.abs(finals[:n_check] - ref)))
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
