"""`zcam selftest PROFILE [--home] [--stage|--camera] [--json]`: the devices' contracts, tier 1.

Runs the first tier of the stage and camera contracts on the profile's devices (the work is
rig.workflows.selftest: nothing outside the soft limits, no fault injected) and prints one line
per check: `pass`, `FAIL` with the rule it broke and what happened, or `n/a` with why, then a
summary. `--home` lets the checks home a bench stage (an emulated one always homes). Exit 0
when no check failed, 1 when one did (a device that breaks its contract), 2 for invalid input.
"""

from __future__ import annotations

import argparse
import json
import sys

from zcam.rig.errors import ExitCode


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.selftest import selftest

    devices = tuple(d for d in ("stage", "camera") if getattr(args, d)) or ("stage", "camera")
    report = selftest(args.profile, home=args.home, devices=devices)
    if args.json:
        print(json.dumps(report.to_json(), indent=2))
    else:
        for result in report.results:
            print(result.line())
        print(f"selftest: {report.summary()}")
    if report.failed:
        print(f"zcam: selftest: {report.summary()}", file=sys.stderr)
        return ExitCode.FAILURE
    return ExitCode.OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam selftest`."""
    parser = subparsers.add_parser(
        "selftest",
        help="run the first tier of the stage and camera contracts on the profile's devices",
        description="Check the profile's stage and camera against their contracts (tier 1: no "
        "fault injected, nothing outside the soft limits); one line per check.",
    )
    parser.add_argument("profile", help="bundled profile name or path to a .toml file")
    parser.add_argument("--home", action="store_true", help="let the checks home a bench stage")
    parser.add_argument("--stage", action="store_true", help="check the stage only")
    parser.add_argument("--camera", action="store_true", help="check the camera only")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.set_defaults(func=_command)
