"""The ``servct-reg`` command line.

Each sub-command lives in its own module under :mod:`servct_reg.commands` and
defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``;
modules are discovered, so adding a command touches no shared file. Command
modules import only light modules at the top and the library inside ``run``,
so ``servct-reg --help`` starts without loading Open3D, OpenCV or SimpleITK.

Exit statuses:

- 0: done;
- 2: bad input (:class:`~servct_reg.errors.InputError`) or a failed write
  (any ``OSError``): one line, ``servct-reg: error: <file>: <problem>``;
- 130: interrupted (Ctrl-C, SIGINT): one line, ``servct-reg: interrupted``;
- 128 + N: terminated by signal N (143 for SIGTERM, 129 for SIGHUP).

On every one of these paths the temporaries of unfinished outputs are removed
(:mod:`servct_reg.outputs`), so no partial output is left behind.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import pkgutil
import signal
import sys

from . import __version__, commands
from .errors import InputError

#: Signals turned into a clean exit (temporaries removed) with status 128 + signal number.
TERMINATING_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


class Terminated(BaseException):
    """Raised in the main thread when a terminating signal arrives.

    A ``BaseException`` (like ``KeyboardInterrupt``) so that ``except Exception``
    in library code does not swallow it, while ``finally`` blocks, and thus the
    removal of temporaries, still run.
    """

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


def _command_modules():
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"{commands.__name__}.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="servct-reg",
        description="Stereo-endoscopy validation datasets from CT (the SERV-CT method).",
    )
    parser.add_argument("--version", action="version", version=f"servct-reg {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _ignore_further_signals() -> None:
    # A second Ctrl-C or SIGTERM must not interrupt the removal of temporaries.
    for signum in (signal.SIGINT, *TERMINATING_SIGNALS):
        signal.signal(signum, signal.SIG_IGN)


def _on_interrupt(signum, frame):
    _ignore_further_signals()
    raise KeyboardInterrupt


def _on_terminate(signum, frame):
    _ignore_further_signals()
    raise Terminated(signum)


@contextlib.contextmanager
def _signals_as_exceptions():
    """Within the block, SIGINT raises KeyboardInterrupt and SIGTERM/SIGHUP raise Terminated.

    Previous handlers come back afterwards (``main`` may be called in-process,
    e.g. by tests). A signal ignored when we start (``nohup``) stays ignored.
    Outside the main thread signals cannot be handled; nothing changes.
    """
    handlers = {signal.SIGINT: _on_interrupt, **{s: _on_terminate for s in TERMINATING_SIGNALS}}
    previous = {}
    try:
        for signum, handler in handlers.items():
            if signal.getsignal(signum) is signal.SIG_IGN:
                continue  # ignored by whoever started us (nohup, a background job): keep it so
            previous[signum] = signal.signal(signum, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _os_error_line(exc: OSError) -> str:
    problem = exc.strerror or str(exc)
    if exc.filename is None:
        return problem
    names = os.fspath(exc.filename) + ("" if exc.filename2 is None else f" -> {os.fspath(exc.filename2)}")
    return f"{names}: {problem}"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    return run_guarded("servct-reg", lambda: args._run(args))


def run_guarded(prog: str, command) -> int:
    """Run ``command()`` as a command line does and return its exit status.

    The statuses and one-line messages of the module docstring, with ``prog`` as the
    line's prefix (``calibration-check`` uses it too): SIGINT, SIGTERM and SIGHUP become
    exceptions for the duration, so the temporaries of unfinished outputs are removed.
    """
    with _signals_as_exceptions():
        try:
            return int(command() or 0)
        except InputError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # a write (or read) the OS refused: disk full, permissions, ...
            print(f"{prog}: error: {_os_error_line(exc)}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130
        except Terminated as exc:
            print(f"{prog}: terminated ({exc})", file=sys.stderr)
            return 128 + exc.signum


if __name__ == "__main__":
    sys.exit(main())
