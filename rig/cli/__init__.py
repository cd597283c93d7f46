"""The `zcam` command line: one parser, one module per command.

This package is argparse and printing only. Each command module has a `register(subparsers)`
that adds its subparser; `COMMANDS` lists them in the order `zcam --help` shows. A command
module imports its work (the workflows, numpy, matplotlib) inside the function that runs it,
so building the parser stays cheap: `zcam --help` imports none of the numerics.

Exit codes are `zcam.rig.errors.ExitCode`, chosen by the type of what went wrong
(`exit_code`): invalid input 2, a device, run or calibration failure 1 (every other
`ZcamError`), interrupted 130. Problems go to stderr as one line each. Anything else is an
internal error: one line, exit 1, and the traceback with ZCAM_DEBUG=1.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import logging
import os
import re
import sys
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

from zcam.config.errors import InputError, ZcamError, printable
from zcam.config.files import software_version
from zcam.config.names import command_line_names
from zcam.rig.errors import AcquisitionStopped, ExitCode, PortBusy, exit_code

COMMANDS = (
    "demo",
    "config",
    "plan",
    "acquire",
    "stage",
    "selftest",
    "live",
    "inspect",
    "export",
    "import_stack",
    "calibrate",
    "reconstruct",
    "resolution",
    "analyze",
    "design_mask",
    "cache",
    "sim",
)
"""Command modules of this package, in the order of `zcam --help`."""


FLAGS = {
    "binning": "--bin",
    "roi_px": "--roi",
    "iterations": "--iters",
    "lambda_rel": "--lambda",
    "gaps_mm_file": "--gaps-mm",
    "mask_cells_file": "--mask-cells",
    "useq_file": "--useq",
}
"""The Python parameters whose flag is not `--` and the name with dashes
(`zcam.config.names.command_line_names`)."""

_NUMBER = re.compile(r"^-\.?\d")
"""A negative number, which is a value, not an option."""


class _Parser(argparse.ArgumentParser):
    """Every (sub)command parser: exit 2 on a usage error; `-q` accepted at any level; no
    abbreviated options (one that becomes ambiguous later would silently change meaning).

    An option the command does not have is refused before anything else is said about the
    command line, naming it and the close match (`--calibraton`: did you mean
    `--calibration`?); `--json` after a command that has no machine-readable output says so.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars"
        )

    def error(self, message: str) -> NoReturn:
        self.exit(ExitCode.INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        words = [str(word) for word in (sys.argv[1:] if args is None else args)]
        self._refuse_unknown_options(words)
        return super().parse_known_args(words, namespace)

    def _refuse_unknown_options(self, words: list[str]) -> None:
        """Refuse the first option in `words` that this parser does not have. A parser with
        subcommands looks only at the words before its first positional one (the rest are
        its subcommand's)."""
        commands = any(isinstance(a, argparse._SubParsersAction) for a in self._actions)
        skip = 0
        for word in words:
            if skip:
                skip -= 1
                continue
            if word == "--":
                return
            if not word.startswith("-") or _NUMBER.match(word):
                if commands:
                    return
                continue
            name = word.split("=", 1)[0]
            action = self._option_string_actions.get(name)
            if action is None:
                self.error(self._unknown(name))
            if "=" not in word and isinstance(action.nargs, int | None) and action.nargs != 0:
                skip = action.nargs or 1

    def _unknown(self, name: str) -> str:
        if name == "--json":
            return "--json: this command has no machine-readable output"
        options = sorted(o for o in self._option_string_actions if o.startswith("--"))
        if name.startswith("--"):
            close = difflib.get_close_matches(name, options, n=1, cutoff=0.6)
        else:
            close = [o for o in options if o.startswith("-" + name)][:1]
        suggestion = f"; did you mean {close[0]}?" if close else ""
        return f"unrecognized option {name}{suggestion}"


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
        print(f"zcam: {printable(line)}", file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    say(f"warning: {message}")


def _failure_line(error: BaseException) -> str:
    if isinstance(error, KeyboardInterrupt):
        return "interrupted"
    if isinstance(error, (InputError, OSError, AcquisitionStopped, PortBusy)):
        return str(error)
    if isinstance(error, ZcamError):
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
    with _messages(bool(args.quiet), debug), command_line_names(FLAGS):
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
