"""`zcam plan PROFILE`: a dry run of the acquisition plan; nothing is opened or moved.

Prints every event (dark frames first, then the frames in the approach order), the soft-limit
check and the duration estimate, with the speed and acceleration it assumes: the slower of the
profile's and the controller's where `[stage.controller_settings]` states them (`$112`, `$122`
for a GRBL Z axis; `zcam plan` never opens the port); `--json` gives the same as data.
`--useq FILE` also writes the plan as a useq-schema MDASequence (JSON: z positions in µm,
exposure in ms, zcam's own values under metadata.zcam) for pymmcore-plus and Micro-Manager
tools (the `micromanager` extra).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _command(args: argparse.Namespace) -> int:
    from zcam.config.profile import load_profile, problems_of, profile_source
    from zcam.rig.plan import checked_plan, plan_summary, stage_motion

    profile = load_profile(args.profile)
    with problems_of(profile_source(args.profile)):
        plan = checked_plan(profile)
    summary = plan_summary(profile, plan)
    if args.useq is not None:
        summary["useq"] = str(write_useq(profile, plan, Path(args.useq)))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{'seq':>4} {'kind':5} {'index':>5} {'gap_mm':>9} {'target_mm':>10} {'approach_mm':>11}")
    for e in plan.events:
        print(
            f"{e.sequence:4d} {e.kind:5} {e.index:5d} {e.gap_mm:9.4f} {e.target_mm:10.4f} "
            f"{e.approach_mm:11.4f}"
        )
    low, high = plan.soft_limits_mm
    print(f"limits: ok, every target and approach inside [{low}, {high}] mm")
    print(
        f"estimate: {summary['estimate_s']:.2f} s for {len(plan.events)} events, moving at "
        f"{stage_motion(profile.stage).describe()}"
    )
    if args.useq is not None:
        print(f"useq: MDASequence of {len(plan.frames)} z positions written to {summary['useq']}")
    return 0


def write_useq(profile: Any, plan: Any, path: Path) -> Path:
    """Write the plan's MDASequence to `path` (a new or replaced JSON file, written whole)."""
    from zcam.config.errors import InputError
    from zcam.config.files import write_json_atomic
    from zcam.rig.plan import useq_sequence

    if path.is_dir() or not path.parent.is_dir():
        what = "is a folder" if path.is_dir() else f"folder {path.parent} does not exist"
        raise InputError(f"--useq: {path}: {what}; expected a file to write (plan.json)")
    sequence = useq_sequence(profile, plan)
    write_json_atomic(path, json.loads(sequence.model_dump_json()))
    return path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam plan`."""
    parser = subparsers.add_parser(
        "plan",
        help="dry-run a profile's plan: positions, limits, estimate",
        description=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("profile", help="bundled profile name or path to a .toml file")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument(
        "--useq",
        metavar="FILE",
        help="also write the plan as a useq-schema MDASequence (JSON) for pymmcore-plus",
    )
    parser.set_defaults(func=_command)
