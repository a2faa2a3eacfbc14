"""The ``phadapt`` command line: one module per subcommand, each with ``add_parser``
(which sets ``handler``) and a ``run(args)``; shared argument types in `_args`.
"""

import argparse
import os
import sys

from . import _compare, _montecarlo, _reproduce, _systems, _tune

#: The subcommand modules, in the order shown by ``phadapt --help``.
COMMANDS = (_reproduce, _tune, _montecarlo, _compare, _systems)


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit status 2, no usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="phadapt",
        description="Adaptive tracking control of port-Hamiltonian mechanical systems.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def _avoid_xla_cpu_stalls() -> None:
    """Turn off XLA:CPU's multithreaded Eigen pool unless the user chose otherwise.

    That pool has been seen to stall for good on these batches (every thread idle; see
    benchmarks/README.md); the closed loops are elementwise loops that do not use it. XLA reads the flag when the
    backend starts, which importing phadapt does not do, so setting it here works for
    the command line (a Python session must set ``XLA_FLAGS`` before its first jax call).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false".strip()


def main(argv=None) -> int:
    _avoid_xla_cpu_stalls()
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except (ValueError, RuntimeError, OSError, ImportError) as err:
        print(f"phadapt: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
