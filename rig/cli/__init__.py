"""The `zcam` command line: one parser, one module per command.

This package is argparse and printing only. Each command module has a `register(subparsers)`
that adds its subparser; `COMMANDS` lists them in the order `zcam --help` shows. A command
module imports its work (the workflows, numpy, matplotlib) inside the function that runs it,
so building the parser stays cheap: `zcam --help` imports none of the numerics.

Exit codes are `zcam.rig.errors.ExitCode`, chosen by the type of what went wrong
(`exit_code`): invalid input 2, a device or run failure 1, interrupted 130. Problems go to
stderr as one line each. Anything else is an internal error: one line, exit 1, and the
traceback with ZCAM_DEBUG=1.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

from zcam.config.errors import InputError
from zcam.config.files import software_version
from zcam.rig.errors import AcquisitionStopped, ExitCode, PortBusy, RigError, exit_code

COMMANDS = (
    "demo",
    "config",
    "plan",
    "acquire",
    "stage",
    "inspect",
    "export",
    "importing",
    "calibrate",
    "reconstruct",
    "resolution",
    "analyze",
    "design_mask",
    "cache",
    "sim",
)
"""Command modules of this package, in the order of `zcam --help`."""


class _Parser(argparse.ArgumentParser):
    """Every (sub)command parser: exit 2 on a usage error; `-q` accepted at any level."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars"
        )

    def error(self, message: str) -> NoReturn:
        self.exit(ExitCode.INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The full `zcam` parser."""
    parser = _Parser(
        prog="zcam",
        description="Lensless z-stack camera: rig, calibration, reconstruction, analysis.",
        epilog="Exit codes: 0 success, 2 invalid input, 1 runtime failure, 3 problems found by "
        "inspect, 130 interrupted. "
        "`zcam COMMAND --help` says more.",
    )
    parser.set_defaults(quiet=False)
    parser.add_argument("--version", action="version", version=f"zcam {software_version()}")
    parser.add_argument(
        "--json",
        dest="json_before_command",
        action="store_true",
        help="machine-readable output, for the commands that have it (also after the command)",
    )
    subparsers = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(subparsers)
    return parser


def say(message: str) -> None:
    """One problem or note for the user: each line on stderr, prefixed `zcam: `."""
    for line in str(message).splitlines() or [""]:
        print(f"zcam: {line}", file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    say(f"warning: {message}")


def _failure_line(error: BaseException) -> str:
    if isinstance(error, KeyboardInterrupt):
        return "interrupted"
    if isinstance(error, (InputError, OSError, AcquisitionStopped, PortBusy)):
        return str(error)
    if isinstance(error, RigError):
        return f"{error.__class__.__name__}: {error}"
    return (
        f"internal error: {error.__class__.__name__}: {error} "
        "(please report it; ZCAM_DEBUG=1 shows the traceback)"
    )


@contextlib.contextmanager
def _messages(quiet: bool, debug: bool) -> Iterator[None]:
    """Route zcam's log records and warnings to stderr, one `zcam: ` line each."""
    logger = logging.getLogger("zcam")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("zcam: %(message)s"))
    level = logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO
    previous = logger.level
    logger.addHandler(handler)
    logger.setLevel(level)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _show_warning
            yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(previous)


def _reader_went_away() -> int:
    """stdout's reader closed the pipe (`zcam … | head`): stop quietly, as a filter does."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return int(ExitCode.FAILURE)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one `zcam` command and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.json_before_command:
        if not hasattr(args, "json"):
            words = [args.command]
            words += [
                v for k, v in vars(args).items() if k.endswith("_command") and isinstance(v, str)
            ]
            parser.error(f"--json: `zcam {' '.join(words)}` has no machine-readable output")
        args.json = True
    debug = bool(os.environ.get("ZCAM_DEBUG"))
    with _messages(bool(args.quiet), debug):
        try:
            return int(args.func(args) or ExitCode.OK)
        except BrokenPipeError:
            return _reader_went_away()
        except Exception as error:
            if debug:
                raise
            say(_failure_line(error))
            return int(exit_code(error))
        except KeyboardInterrupt as error:
            say(_failure_line(error))
            return int(exit_code(error))


if __name__ == "__main__":
    sys.exit(main())
