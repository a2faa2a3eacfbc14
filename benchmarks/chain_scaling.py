"""The k-link chain on the robots' recursions against the generic autodiff path, in one
process: per trajectory (``monte_carlo`` defaults, 401 saves over 40 s) for each k.

    python benchmarks/chain_scaling.py --k 2 4 8 16 32 --n 64 [--old-n-max-k 16]

Prints one JSON line per (k, path); the generic path is skipped past ``--old-max-k``
(its cost grows as ~k^3.5) or run at ``--old-n`` members there.
"""

import argparse
import json

from _cases import chain_case
from _methods import NUM_SAVE, bench_phadapt


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--k", type=int, nargs="+", default=[2, 4, 8, 16, 32])
    parser.add_argument("--n", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--old-max-k", type=int, default=16)
    parser.add_argument("--old-n", type=int, default=8, help="members past --old-max-k")
    parser.add_argument("--paths", nargs="+", default=["recursive", "autodiff"])
    args = parser.parse_args()
    for k in args.k:
        for path in args.paths:
            n = args.n if path == "recursive" or k <= args.old_max_k else args.old_n
            if n <= 0:
                continue
            system, controller = chain_case(k, recursive=path == "recursive")
            row = bench_phadapt(
                system, controller, [n], args.repeats, chunk=1024, num_save=NUM_SAVE
            )[n]
            print(json.dumps({"k": k, "path": path, "n": n, **row}), flush=True)


if __name__ == "__main__":
    main()
