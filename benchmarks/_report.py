"""The report: the targets of the speed issues, ``results.md`` (the tables of
benchmarks/README.md) and ``scaling.png``, from the runner's results."""

import json
import pathlib

from _common import save_figure


def load_results(path) -> dict:
    """A ``results.json`` as the runner had it: JSON makes the batch sizes and chain
    lengths that key its rows strings, and the report orders and looks them up as ints."""
    r = json.loads(pathlib.Path(path).read_text())

    def by_int(rows):
        return {int(k): v for k, v in rows.items()}

    for key in ("numba", "phadapt", "phadapt_41_saves"):
        r[key]["rows"] = by_int(r[key]["rows"])
    for variant in r.get("shared_step", {}).values():
        variant["rows"] = by_int(variant["rows"])
    r["chain"] = by_int(r.get("chain", {}))
    return r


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
