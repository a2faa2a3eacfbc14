"""``phadapt compare``: the controllers on one shared Monte Carlo set, table and figure."""

import time

from ._args import (
    add_deployment_arguments,
    add_device_argument,
    add_output_arguments,
    add_solver_arguments,
    deployment_from,
    positive,
    positive_int,
    relative_spread,
    run_folder,
    seed,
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
    cmp.add_argument("--n", type=positive_int, default=64, help="members (default 64)")
    cmp.add_argument("--seed", type=seed, default=0)
    cmp.add_argument("--t1", type=positive, default=40.0, metavar="SECONDS")
    cmp.add_argument("--num-save", type=positive_int, default=401)
    cmp.add_argument("--settle-tol", type=positive, default=0.01, metavar="RAD")
    cmp.add_argument("--q0-spread", type=positive, default=0.5, metavar="RAD")
    cmp.add_argument("--param-spread", type=relative_spread, default=0.2, metavar="FRACTION")
    cmp.add_argument("--chunk", type=positive_int, default=64)
    cmp.add_argument(
        "--controllers", nargs="+", choices=tuple(CONTROLLERS), default=list(CONTROLLERS)
    )
    add_solver_arguments(cmp, "batch")
    add_device_argument(cmp)
    add_deployment_arguments(cmp)
    cmp.set_defaults(handler=run)


def run(args) -> int:
    import jax

    from .. import UniformSampler, compare, default_controllers, format_table
    from .._batch import check_memory, write_comparison
    from .._sim import automatic_batching
    from ..plot import plot_comparison, save

    start = time.perf_counter()
    if args.num_save < 2:
        raise ValueError(f"--num-save must be at least 2, got {args.num_save}.")
    args.system = args.model or args.system
    chosen = case_from(args)
    system = chosen.system
    deployment, adaptation = deployment_from(args, system)
    options = solver_options_from(args)
    check_memory(system, args.n, args.num_save)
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
    write_comparison(comparison, folder.dir, run_id=folder.run_id, extra={"seed": args.seed})
    save(plot_comparison(comparison), folder.path("compare.png"))
    final = folder.commit()
    print(format_table(comparison))
    print(
        f"wrote {final}/compare.json compare.md compare.png "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return 0
