"""`zcam reconstruct RUN [RUN …] --calibration C --out DIR`: runs and a calibration to 3D volumes.

    zcam reconstruct RUN --calibration calibration.json --out VOLUME
        [--solver NAME] [--lambda X|auto] [--iters N] [--tol T]
        [--planes all|farthest|i,j,k] [--depth-range-mm A B] [--model sensor|resampled]
        [--kernel mask|psf] [--bin N] [--roi X Y W H] [--scene-margin auto|full|N]
        [--overwrite] [--dry-run] [--json]
    zcam reconstruct RUN [RUN …] --calibration C --out DIR --lambda-rel 0.001,0.003,0.01
        [--solver sparsa,tikhonov] [--model sensor,resampled] [--scheduler tcp://host:8786]
        [--resume]

The frames' true gaps and drifts come from the calibration, evaluated at each frame's stage
read-back; dark frames are averaged and subtracted. Defaults (solver, λ, iterations, tolerance,
depth range, binning, region of interest, scene margin) come from the run's profile `[recon]`
block. `--solver` names a solver of recon's registry (an unknown name is refused listing the
registered ones); `--lambda auto` chooses λ from the data (the discrepancy principle where the
run knows its noise, else GCV; the volume's lambda.png shows the curve). `--kernel psf` builds the kernel from the calibration's own point-source run, which
captures diffraction and fabrication errors that the ideal mask misses. `--planes` reconstructs
from a subset of the frames, as a static sensor would see them. VOLUME holds volume.zarr
(napari opens it), projections.png, slices.png and summary.json.

VOLUME is checked before any work: its parent must exist, and it must not exist (a file never)
unless `--overwrite`, which replaces the old volume only once the new one is complete, so a
failure or Ctrl-C mid-way leaves the old one as it was.

Before it allocates anything large, the command prints its estimate of the peak memory and the
time, and refuses (exit 2) when the memory is not there, naming a binning that fits;
`--dry-run` prints the estimate alone.

Several runs, or a comma list in --lambda-rel, --solver or --model, make a sweep: one task per
(run, setting), written to DIR/<run>/<setting>/ with an index DIR/sweep.json. The tasks run on
dask.distributed when it is installed (pip install 'zcam[dask]'): a local cluster sized to the
machine, or the cluster at --scheduler. `--resume` keeps every volume already finished in DIR.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from zcam.config.errors import InputError
from zcam.rig.storage.output_folders import check_output_folder

if TYPE_CHECKING:
    from zcam.config.recon import ReconOptions

log = logging.getLogger(__name__)

SCENE_MARGIN_HELP = (
    "how far the scene extends past the measurement on each side: auto (default, "
    "recon.scene_margin), the field the measurement constrains well: every point whose shadow "
    "covers the measurement's centre at every gap, ⌊R·(1/D_max + 1/z_max)/δ − (N−1)/2⌋ voxels "
    "a side; full: every point whose shadow falls on the sensor at some gap, ⌈R·(1/D_min + "
    "1/z_min)/δ⌉ a side; or N voxels (0: the measurement's own extent). Cost at the paper's "
    "size (mseq-2-8 at 0.03 mm, 114×171 px, 5–10 mm): auto 45 and 15 a side, a 198×199 scene, "
    "about 1.35× the time per iteration of 0; full 200 a side, 508×569, about 6×"
)


def _lambdas(option: str, text: str | None) -> list[float | str | None]:
    """A comma list of numbers or `auto` (checked by the options model), or [None] for no
    flag."""
    if text is None:
        return [None]
    values: list[float | str | None] = []
    for item in (v.strip() for v in text.split(",") if v.strip()):
        try:
            values.append(item if item == "auto" else float(item))
        except ValueError:
            values = []
            break
    if not values:
        raise InputError(f"{option}: expected numbers (or auto) separated by commas, got {text!r}")
    return values


def _names(option: str, text: str | None) -> list[str | None]:
    """A comma list of names (checked by the options model), or [None] for no flag."""
    if text is None:
        return [None]
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise InputError(f"{option}: expected one or more names separated by commas, got {text!r}")
    return list(names)


def scene_margin(text: str) -> str | int:
    """`auto`, `full` or a whole number of voxels ≥ 0."""
    if text in ("auto", "full"):
        return text
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected auto, full or a whole number ≥ 0, got {text!r}")
    return value


def is_sweep(args: argparse.Namespace, settings: list[ReconOptions]) -> bool:
    """Several runs or settings, or a scheduler named: a sweep into DIR/<run>/<setting>/."""
    return not (
        len(args.run) == 1 and len(settings) == 1 and args.scheduler in (None, "sequential")
    )


def check_out(args: argparse.Namespace, sweep: bool) -> None:
    """Refuse an --out that cannot be written before any work: a file, a missing parent, or an
    existing folder (unless --overwrite for one volume, --resume for a sweep)."""
    if args.out is None:
        if not args.dry_run:
            raise InputError("--out: required (or --dry-run for the estimate alone)")
        return
    if args.dry_run:
        return
    if args.resume and not sweep:
        raise InputError("--resume: only for a sweep (several runs or settings)")
    if args.overwrite and sweep:
        raise InputError(
            "--overwrite: only for a single reconstruction; a sweep keeps its finished volumes "
            "with --resume, or goes to a new --out"
        )
    check_output_folder(args.out, overwrite=args.overwrite, resume=args.resume)


def check_paths(args: argparse.Namespace) -> None:
    """Refuse a missing --calibration before any work."""
    if args.calibration.is_dir():
        raise InputError(
            f"--calibration {args.calibration}: expected a calibration file (zcam calibrate --out), "
            "got a folder"
        )
    if not args.calibration.is_file():
        raise InputError(f"--calibration {args.calibration}: no such file")


def parse_options(args: argparse.Namespace) -> list[ReconOptions]:
    """The options of every setting the flags name (a comma list in --solver, --lambda or
    --model makes several), parsed into the options model, which checks them (and each solver
    named against recon's registry)."""
    from zcam.config.recon import ReconOptions
    from zcam.rig.workflows.sweep import sweep_options

    common = ReconOptions.from_keywords(
        iterations=args.iters,
        tol=args.tol,
        kernel=args.kernel,
        planes=args.planes,
        depth_range_mm=tuple(args.depth_range_mm) if args.depth_range_mm else None,
        binning=args.bin,
        roi_px=tuple(args.roi) if args.roi else None,
        scene_margin=args.scene_margin,
    )
    settings = [
        {"solver": solver, "lambda_rel": lam, "model": model}
        for model in _names("--model", args.model)
        for solver in _names("--solver", args.solver)
        for lam in _lambdas("--lambda", args.lambda_rel)
    ]
    return sweep_options(common, settings)


def _dry_run(args: argparse.Namespace, settings: list[ReconOptions]) -> int:
    from zcam.rig.workflows.reconstruct import prepare

    estimates = []
    for run in args.run:
        for options in settings:
            setup = prepare(run, args.calibration, options)
            estimates.append(setup.summary())
            if not args.json:
                print(
                    f"{run}: {setup.options.solver}, {setup.options.model}: "
                    f"{setup.estimate.describe()}"
                )
    if args.json:
        print(json.dumps(estimates if len(estimates) > 1 else estimates[0], indent=2))
    return 0


def _single(args: argparse.Namespace, options: ReconOptions) -> int:
    from zcam.rig.cli.acquire import show_progress
    from zcam.rig.workflows.reconstruct import check_memory, execute, prepare

    setup = prepare(args.run[0], args.calibration, options, allow_damaged=args.allow_damaged)
    log.info("estimate: %s", setup.estimate.describe())
    check_memory(setup)
    result = execute(setup, progress=show_progress(args))
    result.write(args.out, overwrite=args.overwrite)
    summary = {**result.summary, "out": str(args.out)}
    log.info("wrote %s: %s", args.out, ", ".join(sorted(p.name for p in args.out.iterdir())))
    if args.json:
        brief = {k: v for k, v in summary.items() if k != "history"}
        brief["final_objective"] = summary["history"]["objective"][-1]
        print(json.dumps(brief, indent=2))
    else:
        print(
            f"{summary['out']}: {summary['solver']} {summary['iterations']} iterations "
            f"({summary['stop_reason']}), scene {tuple(summary['scene_shape'])}, "
            f"solver {summary['timings_s']['solver_s']:.1f} s, "
            f"total {summary['timings_s']['total_s']:.1f} s"
        )
    return 0


def _sweep(args: argparse.Namespace, settings: list[ReconOptions]) -> int:
    from zcam.rig.workflows.sweep import run_sweep

    outcome = run_sweep(
        args.run,
        args.calibration,
        args.out,
        settings,
        scheduler=None if args.scheduler in (None, "local", "sequential") else args.scheduler,
        use_dask=args.scheduler != "sequential",
        resume=args.resume,
        progress=not getattr(args, "quiet", False),
    )
    if args.json:
        print(json.dumps(outcome.index, indent=2))
    else:
        for task in outcome.index["tasks"]:
            print(
                f"{task['out']}: {task['status']}, {task.get('iterations', '-')} iterations, "
                f"{task.get('solver_s', 0.0):.1f} s"
            )
        print(f"{args.out / 'sweep.json'}: {len(outcome.index['tasks'])} tasks")
    return 0


def _command(args: argparse.Namespace) -> int:
    check_paths(args)
    settings = parse_options(args)
    sweep = is_sweep(args, settings)
    check_out(args, sweep)
    if args.dry_run:
        return _dry_run(args, settings)
    if not sweep:
        return _single(args, settings[0])
    if args.allow_damaged:
        raise InputError("--allow-damaged: only for a single reconstruction, not a sweep")
    return _sweep(args, settings)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam reconstruct`."""
    parser = subparsers.add_parser(
        "reconstruct",
        help="reconstruct 3D volumes from runs and their calibration (one, or a sweep)",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "run", type=Path, nargs="+", help="run folder(s) (from zcam acquire or zcam import)"
    )
    parser.add_argument(
        "--calibration", type=Path, required=True, help="calibration.json (zcam calibrate)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="output folder (must not exist, unless --overwrite, or --resume for a sweep); a "
        "sweep's holds <run>/<setting>/",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out, only once the new volume is complete",
    )
    parser.add_argument(
        "--solver",
        help="a registered solver (an unknown name lists them; the README says which suits which "
        "scene), or a comma list for a sweep (default: recon.solver, sparsa: non-negative L1)",
    )
    parser.add_argument(
        "--lambda",
        "--lambda-rel",
        dest="lambda_rel",
        help="regularization relative to the data (‖Aᵀi‖∞ with ‖A‖ = 1; ‖A‖² for Tikhonov), auto "
        "(chosen from the data: the discrepancy principle where the run knows its noise, else "
        "GCV), or a comma list for a sweep; default: recon.lambda_rel, else the solver's (0.003 "
        "for L1 and Tikhonov, 3e-4 for TV)",
    )
    parser.add_argument("--iters", type=int, help="iteration budget (default: recon.iterations)")
    parser.add_argument(
        "--tol",
        type=float,
        help="stop when the objective changes by at most this, relative, over an iteration; 0 "
        "runs the whole budget (default: recon.tol)",
    )
    parser.add_argument(
        "--planes", default="all", help="all, farthest, or frame indices i,j,k (static sensor)"
    )
    parser.add_argument(
        "--depth-range-mm",
        type=float,
        nargs=2,
        metavar=("A", "B"),
        help="scene depths to reconstruct (default: recon.depth_near_mm, depth_far_mm)",
    )
    parser.add_argument(
        "--model",
        help="sensor: raw pixels against P∘K (default); resampled: data resampled into (p̃, d̃) "
        "against K; or a comma list for a sweep",
    )
    parser.add_argument(
        "--kernel",
        choices=["mask", "psf"],
        default="mask",
        help="mask: the ideal mask; psf: de-scaled point-source frame of the calibration run",
    )
    parser.add_argument(
        "--allow-damaged",
        action="store_true",
        help="leave out frames that are missing or fail their checksum (listed in the summary)",
    )
    parser.add_argument(
        "--bin",
        type=int,
        help="average N×N pixels into one; the model uses the binned pitch (default: recon.bin, 1)",
    )
    parser.add_argument(
        "--roi",
        type=int,
        nargs=4,
        metavar=("X", "Y", "W", "H"),
        help="region of interest in pixels of the full frame, before binning (default: "
        "recon.roi, the whole frame)",
    )
    parser.add_argument(
        "--scene-margin", type=scene_margin, metavar="auto|full|N", help=SCENE_MARGIN_HELP
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="print the memory and time estimate and stop (no --out needed)",
    )
    parser.add_argument(
        "--scheduler",
        help="a sweep on the dask cluster at this address (tcp://host:8786) instead of a local "
        "one; start its workers with one thread, --preload zcam.rig.workflows.sweep and the "
        "README's dask configuration (dask's default MALLOC_TRIM_THRESHOLD_ makes every FISTA "
        "iteration about a third slower)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="a sweep into an existing --out: keep the volumes already finished there",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=_command)
