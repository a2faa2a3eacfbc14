"""``phadapt systems``: the names ``--system`` takes, and the shared system arguments."""


def add_system_arguments(parser):
    """``--system NAME`` | ``--urdf PATH``, ``--payload MASS``, ``--uncertain SPEC``
    (read back by `case_from`). Returns the group of ``--system`` and ``--urdf``, whose
    options exclude each other."""
    from ._args import non_negative

    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--system",
        default="planar_2r",
        metavar="NAME",
        help="planar_2r (default), vertical_2r, pendulum, chain:K, panda, ur5, kinova "
        "(see `phadapt systems`)",
    )
    which.add_argument("--urdf", metavar="PATH", help="any URDF serial chain instead")
    parser.add_argument(
        "--payload", type=non_negative, metavar="MASS", help="robots: payload mass (kg)"
    )
    parser.add_argument(
        "--uncertain",
        metavar="SPEC",
        help="robots: unknown parameters, NAME or NAME=NOMINAL:REAL, comma-separated "
        "(default: payload, its 10 inertial parameters; e.g. payload.m,d1=0:0.5)",
    )
    return which


def case_from(args):
    """The `phadapt._cases.Case` of the arguments `add_system_arguments` added."""
    from .._cases import case

    uncertain = None if args.uncertain is None else parse_uncertain(args.uncertain)
    return case(args.system, urdf=args.urdf, payload_mass=args.payload, uncertain=uncertain)


def parse_uncertain(text: str | None) -> dict:
    """The text of ``--uncertain`` as `phadapt.case`'s ``uncertain``:
    ``"payload,d1=0:0.5"`` -> ``{"payload": None, "d1": (0.0, 0.5)}`` (comma-separated
    ``NAME`` or ``NAME=NOMINAL:REAL``). **Raises** `ValueError` naming the bad item."""
    out = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, values = item.partition("=")
        if not sep:
            out[name] = None
            continue
        try:
            nominal, real = (float(v) for v in values.split(":"))
        except ValueError:
            raise ValueError(
                f"--uncertain item {item!r}: write NAME or NAME=NOMINAL:REAL "
                "(e.g. payload.m=0:1.5)."
            ) from None
        out[name.strip()] = (nominal, real)
    return out


def add_parser(sub) -> None:
    p = sub.add_parser("systems", help="list the systems --system accepts")
    p.set_defaults(handler=run)


def run(args) -> int:
    del args
    from .._cases import SYSTEMS

    try:
        from .._robots import robot_path

        robot_path("panda_description/urdf/panda.urdf")
        import yourdfpy  # noqa: F401

        robots = ""
    except (ImportError, FileNotFoundError):
        robots = '  (not installed: pip install "phadapt[robots]")'
    width = max(map(len, SYSTEMS))
    for name, text in SYSTEMS.items():
        suffix = robots if text.endswith("payload unknown") else ""
        print(f"{name:<{width}}  {text}{suffix}")
    print(f"{'--urdf PATH':<{width}}  any URDF serial chain (--payload MASS, --uncertain SPEC)")
    return 0
