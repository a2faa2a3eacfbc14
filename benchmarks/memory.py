# ruff: noqa: E402
"""Peak memory of a chunked Monte Carlo of the paper's case, in a fresh process.

    python benchmarks/memory.py --n 100000 --chunk 1024

Prints one JSON line: the peak resident set size (``VmHWM``, which includes the Python
+ XLA runtime itself), the resident size right after importing phadapt and
compiling nothing, and the peak after a first one-chunk run (compile included), so the
differences are what compiling and what the batch cost. `monte_carlo` with its defaults
(401 saves), as run.py times it.
"""

import argparse
import json
import time


def _status_gib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def rss_gib() -> float:
    return _status_gib("VmRSS")


def peak_gib() -> float:
    """This process's own peak RSS (``VmHWM``). Not ``ru_maxrss``: Linux carries that
    across ``execve``, so a child of a big process (the runner) reports the parent's
    size at fork as its own peak."""
    return _status_gib("VmHWM")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--chunk", type=int, default=1024)
    parser.add_argument(
        "--batching", choices=("per-member", "shared-step"), default="per-member"
    )
    args = parser.parse_args(argv)
    import phadapt

    system = phadapt.planar_2r()
    controller = phadapt.AdaptivePH(system, phadapt.paper_trajectory(), phadapt.paper_gains())
    baseline = rss_gib()

    def run(n):
        return phadapt.monte_carlo(
            system, controller, n, chunk=args.chunk, progress=False, batching=args.batching
        )

    run(args.chunk)
    compiled = peak_gib()
    start = time.perf_counter()
    result = run(args.n)
    wall = time.perf_counter() - start
    peak = peak_gib()
    print(
        json.dumps(
            {
                "n": args.n,
                "chunk": args.chunk,
                "batching": args.batching,
                "peak_rss_gib": peak,
                "baseline_rss_gib": baseline,
                "peak_after_compile_gib": compiled,
                "wall_s": wall,
                "per_trajectory_s": wall / args.n,
                "all_succeeded": bool(result.succeeded.all()),
            }
        )
    )


if __name__ == "__main__":
    main()
