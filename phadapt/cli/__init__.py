"""The ``phadapt`` command line (``phadapt --help``): reproduce, tune, montecarlo, compare.

import phadapt.cli
phadapt.cli.main(["reproduce", "--out", "results"])
"""

from ._main import build_parser as build_parser, main as main

__all__ = ["build_parser", "main"]
