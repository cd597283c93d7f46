"""`zcam analyze`: 3D MTF analysis, Radon check and Fig. 3/4-like figures per mask.

The work is `zcam.recon.analysis.analyze` (then `MaskAnalyses.write`); this module turns the
options into its arguments and checks them first, so that a bad option is refused, naming it,
before any computation (InputError, exit 2). Without a profile the grids are the profile
defaults, the paper's configuration (114 × 171 pixels of 0.0768 mm, gaps 5–10 mm in 64 steps
uniform in 1/gap, scene depths 5–10 mm), and the masks the paper's. Masks are named as in
`zcam.recon.masks.mask_from_name`, optionally with a pitch: `mseq-2-4@0.1`.

A one-line summary per mask (or analysis.json with `--json`) goes to stdout, progress (the
`zcam.recon.analysis` logger) to stderr unless `-q`. `--out` must not exist unless `--overwrite`; the
folder is built beside it and moved into place once complete (`zcam.rig.storage.output_folders`), so a
failure or an interrupt leaves no folder, or the old one as it was.
"""

from __future__ import annotations

import argparse
import json
import shutil

from zcam.config.errors import InputError

PAPER_MASKS_HELP = "pinhole, stereo, mseq-2-4@0.1 and mseq-2-8 (at 0.03 mm)"


def _command(args: argparse.Namespace) -> int:
    if args.planes is not None and args.planes < 1:
        raise InputError(f"--planes: expected K ≥ 1, got {args.planes}")
    if not 0 < args.noise_floor < 1:
        raise InputError(f"--noise-floor: expected 0 < value < 1, got {args.noise_floor}")
    from zcam.rig.storage.output_folders import check_output_folder, move_into_place, staging_folder

    out = check_output_folder(args.out, overwrite=args.overwrite)

    from zcam.config.profile import Profile, load_profile
    from zcam.recon import analysis

    masks = None
    if args.mask:
        masks = []
        for text in args.mask:
            try:
                masks.append(analysis.parse_mask(text))
            except InputError as error:
                raise InputError(f"--mask: {error}") from None
    profile = load_profile(args.profile) if args.profile else None
    measurement, scene = analysis.analysis_grids(profile if profile is not None else Profile())
    if args.planes is not None and args.planes > measurement.shape[0]:
        raise InputError(
            f"--planes: expected K ≤ {measurement.shape[0]} (the stack's frames), got {args.planes}"
        )
    results = analysis.analyze(
        masks,
        measurement=measurement,
        scene=scene,
        profile=profile,
        falloff=args.falloff,
        planes=args.planes,
        noise_floor=args.noise_floor,
    )
    staging = staging_folder(out)
    try:
        results.write(staging)
        move_into_place(staging, out, overwrite=args.overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    summary = results.summary
    print(json.dumps(summary, indent=2) if args.json else analysis.format_summary(summary))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam analyze`."""
    parser = subparsers.add_parser(
        "analyze",
        help="3D MTF analysis and figures per mask",
        description="Fig. 3/4-like figures and analysis.json per mask.",
    )
    parser.add_argument(
        "--mask",
        action="append",
        help=f"NAME or NAME@PITCH_MM (repeatable; default: the profile's mask with --profile, "
        f"else the paper's {PAPER_MASKS_HELP})",
    )
    parser.add_argument(
        "--profile",
        help="profile for sensor, gaps, depths (and mask, if no --mask) (default: the built-in "
        "defaults, the paper's configuration)",
    )
    parser.add_argument(
        "--planes",
        type=int,
        help="also compare spectrum coverage: 1, K and all frames (default: no coverage)",
    )
    parser.add_argument(
        "--noise-floor",
        type=float,
        default=1e-3,
        help="coverage floor relative to the full stack's largest singular value (default: 1e-3)",
    )
    parser.add_argument(
        "--falloff",
        action="store_true",
        help="use the fall-off kernel m(α/σ)/σ² (default: m(α/σ), the paper's Eq. 7)",
    )
    parser.add_argument(
        "--out", required=True, help="output folder (required; must not exist, unless --overwrite)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out, only once the new analysis is complete (default: refuse "
        "an existing one)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print analysis.json to stdout (default: one summary line per mask)",
    )
    parser.set_defaults(func=_command)
