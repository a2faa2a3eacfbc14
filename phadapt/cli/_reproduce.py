"""``phadapt reproduce``: the paper's Figures 2-4 and summary.json."""

import time

from .._controllers._paper import PAPER_KA, PAPER_KD, PAPER_KP
from ._args import add_output_arguments, finite, positive, run_folder


def add_parser(sub) -> None:
    rep = sub.add_parser(
        "reproduce", help="reproduce the paper's Figures 2-4 and write summary.json"
    )
    add_output_arguments(rep)
    rep.add_argument("--t1", type=positive, default=40.0, metavar="SECONDS")
    rep.add_argument("--q0", type=finite, nargs=2, default=[0.0, 0.0], metavar=("Q1", "Q2"))
    rep.add_argument("--p0", type=finite, nargs=2, default=[0.0, 0.0], metavar=("P1", "P2"))
    rep.add_argument("--kp", type=positive, nargs=2, default=list(PAPER_KP), metavar=("A", "B"))
    rep.add_argument("--kd", type=positive, nargs=2, default=list(PAPER_KD), metavar=("A", "B"))
    rep.add_argument(
        "--ka", type=positive, nargs=4, default=list(PAPER_KA), metavar=("A", "B", "C", "D")
    )
    rep.set_defaults(handler=run)


def run(args) -> int:
    from ..paper import format_summary, reproduce

    start = time.perf_counter()
    folder = run_folder(args, "reproduce")
    case = {name: getattr(args, name) for name in ("t1", "q0", "p0", "kp", "kd", "ka")}
    summary = reproduce(folder.dir, run_id=folder.run_id, **case)
    final = folder.commit()
    print(format_summary(summary))
    print(
        f"wrote {final}/fig2.png fig3.png fig4.png summary.json "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0
