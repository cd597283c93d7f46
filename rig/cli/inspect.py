"""`zcam inspect RUN`: a run's status, frame counts, positions, saturation and problems.

Problems are frames that cannot be used: a missing chunk, a chunk cut short or that does not
match its checksum, a journal line cut off, and planned frames missing from a run that is no
longer acquiring (a killed run, whose record still says "running", shows as interrupted).
Frames with saturated pixels are listed with their counts. Exits 3 when the run has problems
(0 when it has none); `--json` gives the same as data.
"""

from __future__ import annotations

import argparse
import json

from zcam.config.errors import printable
from zcam.rig.errors import ExitCode


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.storage.inspect import inspect_run

    summary = inspect_run(args.run)
    code = ExitCode.PROBLEMS if summary["problems"] else ExitCode.OK
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
        return code
    for key, value in summary.items():
        if key == "problems":
            continue
        if key == "saturated_frames":
            value = (
                f"{len(value)} frames ("
                + ", ".join(f"frame {k}: {n} px" for k, n in value.items())
                + ")"
                if value
                else "none"
            )
        elif isinstance(value, list):
            value = ", ".join(f"{v:.4f}" if isinstance(v, float) else str(v) for v in value)
        elif isinstance(value, dict):
            value = "; ".join(f"{k} {v}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.4f}"
        print(f"{key}: {printable(str(value))}")
    print(f"problems: {len(summary['problems'])}")
    for problem in summary["problems"]:
        print(f"  {printable(problem)}")
    return code


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam inspect`."""
    parser = subparsers.add_parser(
        "inspect",
        help="summarise a run: status, frames, problems (exit 3 when it has any)",
        description=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("run", help="run folder")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.set_defaults(func=_command)
