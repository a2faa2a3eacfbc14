"""The headline rows on an accelerator, beside the host's CPU in the same process
(``python benchmarks/run.py --gpu-check``).

Rows: the paper's 2R case (law (33)-(34), 40 s, `monte_carlo`'s defaults) at N = 10^5 and
10^6 members, and the Panda with its payload adapted (`phadapt.robots.PayloadSampler`,
40 s) at N = 4096. Each row is timed twice on the accelerator (the first call with its
compile, then the second) and, up to `cpu_max` members, once more on the host's CPU
devices: a ratio from one run on one machine. The goal planned for: 10^5 trajectories of
the 2R case in under 2 s on one GPU (``goal_met``).

On a machine without an accelerator the command refuses, unless told ``allow_cpu`` (the
test suite runs it so at tiny sizes, so that it cannot rot before a GPU is lent).
"""

import os
import time

import jax
import numpy as np

import phadapt

#: 10^5 trajectories x 40 s of the 2R case in under this many seconds on one GPU.
GOAL_SECONDS = 2.0
GOAL_MEMBERS = 100_000


def accelerators() -> list:
    """The devices that are not the host's CPU."""
    return [d for d in jax.devices() if d.platform != "cpu"]


def _cases():
    system = phadapt.planar_2r()
    paper = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    panda = phadapt.case("panda")
    arm = phadapt.AdaptivePH(panda.system, panda.trajectory, panda.gains)
    return {
        "planar_2r": (system, paper, {}),
        "panda": (panda.system, arm, {"sampler": phadapt.robots.PayloadSampler()}),
    }


def _timed(system, controller, n, devices, chunk, t1, extra):
    def run():
        return phadapt.monte_carlo(
            system,
            controller,
            n,
            t1=t1,
            chunk=min(chunk, n),
            devices=devices,
            progress=False,
            **extra,
        )

    start = time.perf_counter()
    run()
    first = time.perf_counter() - start
    start = time.perf_counter()
    result = run()
    seconds = time.perf_counter() - start
    return {
        "first_call_s": first,
        "seconds": seconds,
        "per_trajectory_s": seconds / n,
        "failed": int(np.sum(~np.asarray(result.succeeded))),
        "devices": result.info["devices"],
        "platform": devices[0].platform,
    }


def gpu_check(
    sizes=(100_000, 1_000_000),
    panda_n=4096,
    t1=40.0,
    chunk=65_536,
    cpu_max=100_000,
    allow_cpu=False,
) -> dict:
    """The rows above: `sizes` of the 2R case and `panda_n` Panda members over `t1`
    seconds, chunks of `chunk` members, each on the accelerators and, for sizes up to
    `cpu_max`, on the host's CPUs. Raises `RuntimeError` without an accelerator unless
    `allow_cpu` (then the "accelerator" rows run on the CPU too)."""
    devices = accelerators()
    if not devices:
        if not allow_cpu:
            raise RuntimeError(
                "No accelerator: jax sees only CPU devices "
                f"({jax.devices()}); install jax with CUDA (pip install 'jax[cuda12]') "
                "on a GPU machine, or pass --allow-cpu to check the command itself."
            )
        devices = jax.devices("cpu")
    host = jax.devices("cpu")
    cases = _cases()
    rows = []
    for name, n in [("planar_2r", n) for n in sizes] + [("panda", panda_n)]:
        system, controller, extra = cases[name]
        row = {"case": name, "n": int(n), "t1": t1}
        print(f"{name} N={n} on {devices[0].platform} ...", flush=True)
        row["accelerator"] = _timed(system, controller, n, devices, chunk, t1, extra)
        if n <= cpu_max:
            print(f"{name} N={n} on the host's CPUs ...", flush=True)
            row["cpu"] = _timed(system, controller, n, host, chunk, t1, extra)
            row["speedup"] = row["cpu"]["seconds"] / row["accelerator"]["seconds"]
        rows.append(row)
    goal = next((r for r in rows if r["case"] == "planar_2r" and r["n"] == GOAL_MEMBERS), None)
    return {
        "rows": rows,
        "goal": f"{GOAL_MEMBERS} trajectories x 40 s of the 2R case < {GOAL_SECONDS} s",
        "goal_met": None
        if goal is None or t1 != 40.0
        else goal["accelerator"]["seconds"] < GOAL_SECONDS,
        "accelerator": str(devices[0].device_kind),
        "accelerator_count": len(devices),
        "load_average": list(os.getloadavg()),
    }


def markdown(check: dict) -> str:
    """The rows as a table (seconds of the second call; first call in brackets)."""
    lines = [
        f"Accelerator: {check['accelerator']} x {check['accelerator_count']}; "
        f"goal ({check['goal']}): {check['goal_met']}",
        "",
        "| case | N | t1 [s] | accelerator [s] (first) | CPU [s] (first) | speed-up | failed |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in check["rows"]:
        acc, cpu = row["accelerator"], row.get("cpu")
        cpu_text = "-" if cpu is None else f"{cpu['seconds']:.3g} ({cpu['first_call_s']:.3g})"
        speedup = "-" if cpu is None else f"{row['speedup']:.1f}x"
        lines.append(
            f"| {row['case']} | {row['n']} | {row['t1']:g} | {acc['seconds']:.3g} "
            f"({acc['first_call_s']:.3g}) | {cpu_text} | {speedup} | {acc['failed']} |"
        )
    return "\n".join(lines) + "\n"
