"""The ``phadapt`` command line: one module per subcommand, each with ``add_parser``
(which sets ``handler``) and a ``run(args)``; shared argument types in `_args`.
"""

import argparse
import contextlib
import gc
import os
import re
import signal
import sys
import threading

from . import _compare, _montecarlo, _reproduce, _systems, _tune

#: The subcommand modules, in the order shown by ``phadapt --help``.
COMMANDS = (_reproduce, _tune, _montecarlo, _compare, _systems)


class Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # Any negative number is a value, not an option: argparse before Python 3.13
        # takes "-1e-3" for an option ("--q0 -1e-3 0: expected 2 arguments").
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)(e[-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE
        )

    def error(self, message):  # one clear line, exit status 2, no usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``phadapt`` argument parser, with one subparser per subcommand (``reproduce``,
    ``tune``, ``montecarlo``, ``compare``); the Command line page of the documentation is
    generated from it.

    **Returns:** an ``argparse.ArgumentParser``.
    """
    parser = Parser(
        prog="phadapt",
        description="Adaptive tracking control of port-Hamiltonian mechanical systems.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def _compilation_cache() -> str | None:
    """Keep compiled programs between invocations (JAX's persistent compilation cache), in
    ``$PHADAPT_CACHE_DIR`` or the user's cache folder; ``PHADAPT_CACHE_DIR=""`` turns it
    off. A second run of the same command then skips most of its compile time."""
    folder = os.environ.get("PHADAPT_CACHE_DIR")
    if folder is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(
            os.path.expanduser("~"), ".cache"
        )
        folder = os.path.join(base, "phadapt", "jax")
    if not folder:
        return None
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # Importing phadapt may have compiled small programs already, which fixes the cache
    # as "off" for the process; start it afresh with the folder.
    compilation_cache.reset_cache()
    return folder


def main(argv=None) -> int:
    """Run the ``phadapt`` command line (the ``phadapt`` console script and
    ``python -m phadapt``).

    Keeps compiled programs in the persistent compilation cache, then runs the
    subcommand (XLA's configuration is the one importing phadapt sets). Errors are printed
    as one line on stderr instead of a traceback; an interrupted run (Ctrl-C) names the
    folder to resume.

    **Arguments:**

    - `argv`: the arguments (default ``sys.argv[1:]``).

    **Returns:** the exit status: 0 on success; 2 when the input is refused (a wrong
    option or combination of options, a refused ``--urdf`` file, an output folder that
    holds something else: every `ValueError`, raised before the run or on resuming it);
    1 when the run fails (`RuntimeError`, `OSError`, `ImportError`, or no usable result);
    130 when it is interrupted.
    """
    args = build_parser().parse_args(argv)
    try:
        _compilation_cache()
        if getattr(args, "devices", None) is not None:
            from .._devices import use_cpu_devices

            use_cpu_devices(args.devices)
        with interrupts_outside_finalizers():
            return args.handler(args)
    except ValueError as err:  # the input is refused (a URDFError too), as by argparse
        folder = getattr(args, "_run_folder", None)
        if folder is not None:
            folder.discard_refused()
        print(f"phadapt: error: {err}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError, ImportError) as err:
        print(f"phadapt: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"phadapt: {_interrupted(args)}", file=sys.stderr)
        return 130


def _in_a_finalizer(frame) -> bool:
    """Whether `frame` runs inside a garbage-collection callback or a ``__del__``, where
    Python reports an exception as "ignored" and carries on."""
    callbacks = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    while frame is not None:
        if frame.f_code.co_name == "__del__" or frame.f_code in callbacks:
            return True
        frame = frame.f_back
    return False


def _on_interrupt(signum, frame):
    if _in_a_finalizer(frame):
        # JAX runs a callback at every collection: a KeyboardInterrupt raised in it is
        # lost and the run would go on. Deliver the signal again once it has returned.
        threading.Timer(0.01, os.kill, (os.getpid(), signum)).start()
        return
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupts_outside_finalizers():
    """Ctrl-C as a `KeyboardInterrupt` that is never raised inside a finalizer (in the
    main thread; elsewhere signals are not this thread's to handle)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _on_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _interrupted(args) -> str:
    """What an interrupted command tells: the unfinished folder and how to go on."""
    folder = getattr(args, "_run_folder", None)
    if folder is None or not folder.dir.exists():
        return "interrupted"
    if hasattr(args, "resume"):
        return f"interrupted; resume with --resume {folder.final}"
    return f"interrupted; {folder.dir} is unfinished: rerun with --overwrite to start again"


if __name__ == "__main__":
    sys.exit(main())
