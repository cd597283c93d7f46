"""`zcam calibrate`: fit a calibration from point-source runs and write calibration.json.

    zcam calibrate RUN [--source-depth-mm Z] [--second RUN2 --second-depth-mm Z2]
                   [--lead-mm L [--hold-lead] | --fit-lead] --out calibration.json
                   [--report DIR]
    zcam calibrate [RUN] --acquire PROFILE --out calibration.json …   acquire RUN first
    zcam calibrate RUN --ideal --out calibration.json                  exact gaps, no drift

A run is read through `zcam.rig.storage`: its completed frames, their stage readings s (the
journal's `stage_mm`: whole steps, DESIGN.md §4) and planned gaps (the nominal gaps), its dark
frames, and its profile (mask, pixel pitch, bit depth). The source depth defaults to the
profile's simulated point source when there is one on the axis. With two runs, the difference
of the two depths is taken as known and z_s is fitted (see `zcam.calib.models`).
`--wavelength-nm` fits against diffraction-aware templates; it defaults to the profile's
simulated wavelength when its renderer has diffraction on.
`--lead-mm` adds a periodic lead-screw term to the drift model; its period is in stage readings
(the stage reading per screw turn, DESIGN.md §4) and is fitted within ±10 % of the value given
(`--hold-lead` keeps it as given); `--fit-lead` searches for it when it is not given.

`--acquire PROFILE` first acquires the profile's plan with the rig's engine into RUN (default:
`<stem of --out>_run` beside the calibration file; it must not exist yet), then fits it. The
profile is checked before anything moves: a simulated camera must render one on-axis point
source, and the source depth must be known. An acquisition that stops early exits 1 (130 when
interrupted) with the command that resumes it.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from zcam.config.errors import InputError
from zcam.rig.cli.acquire import report_stopped, resume_hint, show_progress
from zcam.rig.errors import AcquisitionStopped

log = logging.getLogger(__name__)


def check_out(out: Path) -> None:
    """Refuse an --out that cannot be written, before any fitting or acquisition."""
    from zcam.rig.storage.output_folders import check_writable

    if out.is_dir():
        raise InputError(f"--out {out}: expected a calibration file name, got a folder")
    if out.exists():
        raise InputError(
            f"--out {out}: already exists (reconstructions may refer to it); choose another name"
        )
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: the folder {out.parent} does not exist")
    check_writable(out.parent, f"--out {out}")


def check_options(args: argparse.Namespace) -> None:
    """Refuse non-physical or contradictory options before any work, naming the option."""
    from zcam.rig.workflows.calibrate import check_positive

    check_positive(
        **{
            "--source-depth-mm": args.source_depth_mm,
            "--second-depth-mm": args.second_depth_mm,
            "--wavelength-nm": args.wavelength_nm,
            "--lead-mm": args.lead_mm,
        }
    )
    if args.drift_degree < 0:
        raise InputError(f"--drift-degree: expected 0 or more, got {args.drift_degree}")
    if args.second_depth_mm is not None and args.second is None:
        raise InputError("--second-depth-mm: only meaningful with --second RUN2")
    if args.second is not None and args.second_depth_mm is None:
        raise InputError("--second-depth-mm: expected the second source depth (mm)")
    if args.ideal and (args.lead_mm is not None or args.fit_lead or args.hold_lead):
        raise InputError("--lead-mm: not used with --ideal, which fits no drift")
    if args.hold_lead and (args.lead_mm is None or args.fit_lead):
        raise InputError("--hold-lead: expected --lead-mm L to hold, and no --fit-lead")
    if args.overwrite and not args.report:
        raise InputError("--overwrite: only meaningful with --report FOLDER")
    if not args.acquire and args.run is None:
        raise InputError("RUN: expected a run folder (or --acquire PROFILE)")


def lead_fit(args: argparse.Namespace) -> str:
    """The drift fit's handling of the lead-screw period (zcam.calib.models.LeadFit)."""
    if args.hold_lead:
        return "hold"
    return "search" if args.fit_lead and args.lead_mm is None else "refine"


def _acquired_run(args: argparse.Namespace, out: Path) -> Path | int:
    """The run acquired with --acquire, or the exit code of an acquisition that stopped."""
    from zcam.rig.workflows.calibrate import acquire_point_source

    run_dir = Path(args.run) if args.run else out.with_name(out.stem + "_run")
    try:
        acquire_point_source(
            args.acquire,
            run_dir,
            source_depth_mm=args.source_depth_mm,
            progress=show_progress(args),
        )
    except AcquisitionStopped as error:
        hint = f"{resume_hint(args.acquire, run_dir)}, then zcam calibrate {run_dir} --out …"
        return report_stopped(error, hint)
    log.info("%s: acquired", run_dir)
    return run_dir


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.calibrate import (
        calibrate,
        check_report_folder,
        summary,
        write_report,
    )

    out = Path(args.out)
    check_out(out)
    check_options(args)
    if args.report:
        check_report_folder(args.report, args.overwrite, option="--report")
    run_dir: Path | int = _acquired_run(args, out) if args.acquire else Path(args.run)
    if isinstance(run_dir, int):
        return run_dir
    runs = [run_dir] if args.second is None else [run_dir, Path(args.second)]
    depths = (
        args.source_depth_mm
        if args.second is None
        else [args.source_depth_mm, args.second_depth_mm]
    )
    calibration = calibrate(
        runs,
        source_depth_mm=depths,
        ideal=args.ideal,
        wavelength_nm=args.wavelength_nm,
        drift_degree=args.drift_degree,
        lead_mm=args.lead_mm,
        lead_fit=lead_fit(args),
        allow_damaged=args.allow_damaged,
    )
    calibration.write(out)
    if args.report:
        write_report(calibration, args.report, overwrite=args.overwrite)
    figures = summary(calibration)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            print(f"{key}: {value}")
    log.info("%s: written", out)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam calibrate`."""
    parser = subparsers.add_parser(
        "calibrate",
        help="fit scale, drift and the true gaps from a point-source run",
        description="Fit per-position PSF scale and drift, then the gap and drift models, "
        "from a point-source z-stack; write calibration.json.",
    )
    parser.add_argument("run", nargs="?", help="run folder (the acquired one with --acquire)")
    parser.add_argument("--out", required=True, help="calibration file to write (JSON)")
    parser.add_argument(
        "--source-depth-mm",
        type=float,
        help="source depth z_s (mm); default: the profile's simulated on-axis point, if any",
    )
    parser.add_argument("--second", help="a second run, the source at another depth")
    parser.add_argument("--second-depth-mm", type=float, help="source depth of --second (mm)")
    parser.add_argument(
        "--report", help="folder for the report plots (must not exist, unless --overwrite)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --report folder (the calibration file is never replaced)",
    )
    parser.add_argument("--acquire", metavar="PROFILE", help="acquire RUN with this profile first")
    parser.add_argument(
        "--ideal", action="store_true", help="exact gaps from the run, no drift (ideal data)"
    )
    parser.add_argument(
        "--wavelength-nm", type=float, help="fit diffraction-aware templates at this wavelength"
    )
    parser.add_argument(
        "--drift-degree",
        type=int,
        default=2,
        help="drift polynomial degree in the gap (default: 2)",
    )
    parser.add_argument(
        "--lead-mm",
        type=float,
        help="lead-screw period of a periodic drift term, in stage readings: the stage reading "
        "per screw turn (steps per turn / steps per mm); fitted within ±10%% of it, so a period "
        "quoted as carriage travel per turn fits too (default: no periodic term)",
    )
    parser.add_argument(
        "--fit-lead",
        action="store_true",
        help="search for the lead-screw period when --lead-mm is not given",
    )
    parser.add_argument(
        "--hold-lead", action="store_true", help="keep the --lead-mm period as given, unfitted"
    )
    parser.add_argument(
        "--allow-damaged",
        action="store_true",
        help="leave out frames that are missing or fail their checksum (listed in the inputs)",
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.set_defaults(func=_command)
