"""`zcam acquire PROFILE --out RUN [--resume] [--home]`: acquire a z-stack into a run folder.

The plan is checked against the soft limits, and RUN is checked, before any device is opened.
RUN must not exist unless `--resume` is given; a resumed run needs the profile it was started
with. A run that stops early keeps every finished frame and exits 1 (130 on Ctrl-C, or on a
`zcam stage PROFILE stop` from another terminal) with one line saying how to resume it. An
unhomed bench stage is refused before the run folder is made (exit 1, naming `--home`); so is a
port that another command holds (naming it). While `zcam stage PROFILE serve` runs, the
acquisition works through it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zcam.rig.errors import AcquisitionStopped, ExitCode, StageError, exit_code


def resume_hint(profile_arg: str, out: Path | str) -> str:
    """The command that continues an interrupted run."""
    return f"resume with: zcam acquire {profile_arg} --out {out} --resume"


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars unless -q, or when stderr is not a terminal."""
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def report_stopped(error: AcquisitionStopped, hint: str) -> int:
    """Say how far a stopped run got and how to go on; return its exit code."""
    print(f"zcam: {error}; {hint}", file=sys.stderr)
    return int(exit_code(error))


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.cli.stage import spelled_for
    from zcam.rig.workflows.acquire import acquire

    try:
        run = acquire(
            args.profile, args.out, resume=args.resume, home=args.home, progress=show_progress(args)
        )
    except AcquisitionStopped as error:
        return report_stopped(error, resume_hint(args.profile, args.out))
    except StageError as error:
        spelled = spelled_for(args.profile, error)
        if spelled is error:
            raise
        raise spelled from None
    print(f"{args.out}: completed, {len(run.indices)} frames", file=sys.stderr)
    return ExitCode.OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam acquire`."""
    parser = subparsers.add_parser(
        "acquire",
        help="acquire a z-stack into a run folder",
        description=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("profile", help="bundled profile name or path to a .toml file")
    parser.add_argument("--out", required=True, help="run folder (must not exist unless --resume)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run")
    parser.add_argument("--home", action="store_true", help="home the stage before moving")
    parser.set_defaults(func=_command)
