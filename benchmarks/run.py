# ruff: noqa: E402
"""The benchmark runner: phadapt against a scipy loop and hand-written numba, side by side.

    python benchmarks/run.py --quick          # ~3 minutes on 2 cores
    python benchmarks/run.py                  # the full set (N = 16384, k = 16, 100k memory)
    python benchmarks/run.py --gpu-check      # the headline rows on a GPU, beside its host

Writes ``results.json``, ``results.md`` (the tables of benchmarks/README.md) and
``scaling.png`` to ``--out`` (default ``benchmarks/results``). Every timing is the minimum
over repeats, each method timed in the same process, so ratios survive a noisy shared
machine.

The case is the paper's (2R arm, adaptive law (33)-(34), 40 s, all 8 states): members are
drawn by phadapt's default Monte Carlo sampler (``qbar(0)`` within +-0.5 rad, real
parameters within +-20 %), and the same members go to every method. Each method's final
state is checked against a tight reference (scipy DOP853, rtol = atol = 1e-12, on the
hand-written right-hand side): all must be within 1e-6.

phadapt is timed as a user gets it: its public entry points with their defaults and the
configuration ``import phadapt`` sets (one host device per core, as numba uses one thread
per core; no Eigen pool), no flags of the runner's own. The same command records GPU
numbers on a CUDA machine.

The parts: `_cases` (what is measured), `_methods` (how each method is timed), `_suite`
(the full run in order), `_report` (targets, tables, figure), `_common` (shared helpers).
"""

import argparse
import json
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import T1, environment, write_json, write_text


def build_parser() -> argparse.ArgumentParser:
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
        "--gpu-check",
        action="store_true",
        help="the headline rows on the accelerator beside the host's CPU (gpu_check.json)",
    )
    parser.add_argument(
        "--allow-cpu", action="store_true", help="--gpu-check without an accelerator"
    )
    parser.add_argument(
        "--gpu-sizes",
        type=int,
        nargs="+",
        default=(100_000, 1_000_000),
        help="--gpu-check: the 2R sizes",
    )
    parser.add_argument("--gpu-panda", type=int, default=4096, help="--gpu-check: Panda N")
    parser.add_argument("--gpu-t1", type=float, default=T1, help=argparse.SUPPRESS)
    parser.add_argument("--gpu-chunk", type=int, default=65_536, help=argparse.SUPPRESS)
    parser.add_argument("--cpu-max", type=int, default=100_000, help=argparse.SUPPRESS)
    parser.add_argument(
        "--panda",
        type=float,
        nargs=3,
        metavar=("N", "T1", "SCIPY_N"),
        default=(256, 40.0, 2),
        help="Panda section sizes",
    )
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    out = pathlib.Path(args.out)
    if args.only == "panda":  # benchmarks/panda.py
        import panda

        n, t1, scipy_n = args.panda
        row = panda.bench_panda(int(n), t1, int(scipy_n))
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "panda.json", row)
        print(json.dumps(row, indent=1))
        return
    if args.gpu_check:
        from gpu_check import gpu_check, markdown

        try:
            check = gpu_check(
                args.gpu_sizes,
                args.gpu_panda,
                args.gpu_t1,
                args.gpu_chunk,
                args.cpu_max,
                allow_cpu=args.allow_cpu,
            )
        except RuntimeError as err:  # no accelerator: one line, not a traceback
            raise SystemExit(f"run.py --gpu-check: {err}") from None
        check["environment"] = environment()
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "gpu_check.json", check)
        write_text(out / "gpu_check.md", markdown(check))
        print(markdown(check))
        return
    if args.chain_row:  # one row of bench_chain, in its own process
        from _methods import chain_row

        print(json.dumps(chain_row(*args.chain_row, args.chunk, not args.paper_ka)))
        return
    out.mkdir(parents=True, exist_ok=True)
    if args.sampled:
        from _cases import members, paper_case
        from _methods import bench_sampled

        system, controller = paper_case()
        x0, theta = members(system, controller, args.sampled)
        row = bench_sampled(system, controller, x0, theta, args.sampled, 4, args.t1)
        row["environment"] = environment()
        write_json(out / "sampled.json", row)
        print(json.dumps({k: v for k, v in row.items() if k != "environment"}, indent=1))
        return
    from _report import markdown, plot
    from _suite import run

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
