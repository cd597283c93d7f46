"""`zcam resolution`: the closed-form lateral and axial resolution limits (paper §4).

The numbers are `zcam.recon.resolution.report`'s. Each of mask radius, pixel pitch and gap comes
from its option or, when the option is left out, from `--profile` (the mask's support radius,
the sensor's pixel pitch, the plan's far gap, and the recon depth range for the depths). Text
or `--json` on stdout; an invalid or missing value raises InputError naming its option (exit 2).
"""

from __future__ import annotations

import argparse
import json
import math

from zcam.config.errors import InputError


def _finite_positive(option: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{option}: expected a finite value > 0, got {value}")


def _command(args: argparse.Namespace) -> int:
    from zcam.recon import resolution

    radius = args.mask_radius_mm
    pitch = args.pixel_pitch_mm
    gap = args.gap_mm
    depths = args.depth_mm or []
    if args.profile:
        from zcam.config.profile import load_profile
        from zcam.recon.masks import mask_from_settings

        profile = load_profile(args.profile)
        if radius is None:
            radius = mask_from_settings(profile.mask).support_radius_mm
        if pitch is None:
            pitch = profile.frame_pixel_pitch_mm
        if gap is None:
            gap = profile.plan.gap_far_mm
        depths = depths or [profile.recon.depth_near_mm, profile.recon.depth_far_mm]
    for option, value in (
        ("--mask-radius-mm", radius),
        ("--pixel-pitch-mm", pitch),
        ("--gap-mm", gap),
    ):
        if value is None:
            raise InputError(f"{option}: required without --profile")
        _finite_positive(option, value)
    for depth in depths:
        _finite_positive("--depth-mm", depth)
    if args.target_lateral_um is not None:
        _finite_positive("--target-lateral-um", args.target_lateral_um)
    limits = resolution.ResolutionLimits(radius, pitch, gap)
    result = resolution.report(limits, list(depths), args.target_lateral_um)
    print(json.dumps(result, indent=2) if args.json else resolution.format_report(result))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam resolution`."""
    parser = subparsers.add_parser(
        "resolution",
        help="closed-form lateral/axial resolution limits",
        description="δ_p, f_z,max, lateral and axial resolution (paper §4).",
    )
    parser.add_argument(
        "--mask-radius-mm",
        type=float,
        help="R_m, radius of the mask's support (mm) (default: the profile mask's; required "
        "without --profile)",
    )
    parser.add_argument(
        "--pixel-pitch-mm",
        type=float,
        help="sensor pixel pitch Δp (mm) (default: the profile's; required without --profile)",
    )
    parser.add_argument(
        "--gap-mm",
        type=float,
        help="sensor gap D (mm) (default: the profile's far gap; required without --profile)",
    )
    parser.add_argument(
        "--depth-mm",
        type=float,
        nargs="+",
        help="scene depths z (mm) (default: the profile's near and far depths; none without "
        "--profile)",
    )
    parser.add_argument(
        "--target-lateral-um",
        type=float,
        help="target lateral resolution L (µm): report the depths where it holds (default: none)",
    )
    parser.add_argument(
        "--profile",
        help="take mask, sensor, gaps and depths from this profile (name or .toml path) for the "
        "options left out (default: none)",
    )
    parser.add_argument(
        "--json", action="store_true", help="machine-readable output (default: text lines)"
    )
    parser.set_defaults(func=_command)
