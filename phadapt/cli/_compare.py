"""``phadapt compare``: the controllers on one shared Monte Carlo set, table and figure."""

import time

from ._args import (
    add_batch_arguments,
    add_draw_arguments,
    add_output_arguments,
    deployment_from,
    run_folder,
    solver_options_from,
)
from ._systems import add_system_arguments, case_from


def add_parser(sub) -> None:
    from .._batch import CONTROLLERS

    cmp = sub.add_parser(
        "compare",
        help="run nominal, PH adaptive, Slotine-Li, computed torque and PD+ on one "
        "shared Monte Carlo set (the paper's 2R case by default)",
    )
    add_output_arguments(cmp)
    which = add_system_arguments(cmp)
    which.add_argument("--model", choices=("planar_2r", "vertical_2r"), help="as --system")
    add_draw_arguments(cmp, members=64)
    add_batch_arguments(cmp, chunk=64)
    cmp.add_argument(
        "--controllers", nargs="+", choices=tuple(CONTROLLERS), default=list(CONTROLLERS)
    )
    cmp.set_defaults(handler=run)


def run(args) -> int:
    import jax

    from .. import UniformSampler, compare, default_controllers, format_table
    from .._batch import check_memory, write_comparison
    from .._config import command_precision
    from .._sim import automatic_batching, check_sample_memory
    from ..plot import plot_comparison, save

    start = time.perf_counter()
    precision = command_precision()
    if args.num_save < 2:
        raise ValueError(f"--num-save must be at least 2, got {args.num_save}.")
    args.system = args.model or args.system
    chosen = case_from(args)
    system = chosen.system
    deployment, adaptation = deployment_from(args, system)
    options = solver_options_from(args)
    check_memory(system, args.n, args.num_save)
    check_sample_memory(deployment, args.t1, args.num_save, system.dof, min(args.chunk, args.n))
    folder = run_folder(args, "compare")
    grid = {name: getattr(args, name) for name in ("n", "t1", "num_save", "settle_tol")}
    sampler = UniformSampler(q0_spread=args.q0_spread, param_spread=args.param_spread)
    # One chunk per law (the default): each law's program runs once, so it is compiled
    # for one evaluation; with more chunks, optimised.
    batching = None
    if args.n <= args.chunk:
        batching = automatic_batching(options, deployment, args.n, args.t1, compile_once=True)
    controllers = default_controllers(
        system,
        chosen.trajectory,
        chosen.gains,
        names=tuple(args.controllers),
        adaptation=adaptation,
    )
    comparison = compare(
        system,
        controllers,
        key=jax.random.key(args.seed),
        sampler=sampler,
        chunk=args.chunk,
        options=options,
        deployment=deployment,
        batching=batching,
        **grid,
    )
    write_comparison(
        comparison,
        folder.dir,
        run_id=folder.run_id,
        extra={"seed": args.seed, "precision": precision},
    )
    save(plot_comparison(comparison), folder.path("compare.png"))
    final = folder.commit()
    print(format_table(comparison))
    print(
        f"wrote {final}/compare.json compare.md compare.png "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0
