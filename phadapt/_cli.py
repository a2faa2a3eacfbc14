"""The ``phadapt`` command line."""

import argparse
import sys
import time


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit status 2, no usage dump
        self.exit(2, f"phadapt: error: {message}\n")


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="phadapt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    rep = sub.add_parser(
        "reproduce", help="reproduce the paper's Figures 2-4 and write summary.json"
    )
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--t1", type=_positive, default=40.0, metavar="SECONDS")
    rep.add_argument("--q0", type=_finite, nargs=2, default=[0.0, 0.0], metavar=("Q1", "Q2"))
    rep.add_argument("--p0", type=_finite, nargs=2, default=[0.0, 0.0], metavar=("P1", "P2"))
    rep.add_argument("--kp", type=_positive, nargs=2, default=[20.0, 20.0], metavar=("A", "B"))
    rep.add_argument("--kd", type=_positive, nargs=2, default=[10.0, 10.0], metavar=("A", "B"))
    rep.add_argument(
        "--ka",
        type=_positive,
        nargs=4,
        default=[3.0, 3.0, 10.0, 10.0],
        metavar=("A", "B", "C", "D"),
    )
    return parser


def _reproduce(args) -> int:
    from ._reproduce import format_summary, reproduce

    start = time.perf_counter()
    summary = reproduce(
        args.out, t1=args.t1, q0=args.q0, p0=args.p0, kp=args.kp, kd=args.kd, ka=args.ka
    )
    print(format_summary(summary))
    print(
        f"wrote {args.out}/fig2.png fig3.png fig4.png summary.json "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {"reproduce": _reproduce}
    try:
        return handlers[args.command](args)
    except (ValueError, RuntimeError, OSError) as err:
        print(f"phadapt: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
