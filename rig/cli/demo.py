"""`zcam demo [--out DIR] [--quick] [--mask FILE]`: the whole job on the bundled simulated rig.

It acquires a point-source stack, calibrates the (deliberately imperfect) stage, acquires the
paper's five 0.2 mm balls, reconstructs them (on a scene that holds every ball with 8 voxels to
spare, which the summary states, instead of the `--scene-margin auto` default) and compares the
volume with the simulator's truth. The profiles used are written to DIR/profiles, so every step can be rerun by hand
(`zcam acquire DIR/profiles/scene.toml …`). `--quick` uses 16 positions and 20 iterations; the
full demo the profile's 64 positions and its iterations. `--mask FILE` puts another mask on the
rig: a profile snippet (.toml, such as the mask.toml of `zcam design-mask`) or a mask image
(PNG or TIFF, one pixel per cell, at `--mask-pitch-mm`, default the rig's 0.03 mm). Progress
and timings go to stderr; the final table and where the outputs are go to stdout.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

QUICK_POSITIONS = 16
QUICK_ITERATIONS = 20


def _print_summary(summary: dict[str, Any]) -> None:
    print(f"zcam demo: done in {summary['total_s']:.1f} s; outputs in {summary['out']}/")
    print(
        "ball  centre (x, y, z) mm       offset Δz̃ Δỹ Δx̃ (voxels)   Δz Δy Δx (µm)"
        "          FWHM z (voxels, µm)"
    )
    for k, ball in enumerate(summary["balls"]):
        x, y, z = ball["centre_mm"]
        voxels = " ".join(f"{v:+6.2f}" for v in ball["offset_voxels"])
        micrometres = " ".join(f"{v:+6.0f}" for v in ball["offset_um"])
        print(
            f"{k:4d}  ({x:+5.2f}, {y:+5.2f}, {z:5.2f})   {voxels}   {micrometres}   "
            f"{ball['axial_fwhm_voxels']:5d} {ball['axial_fwhm_um']:8.0f}"
        )
    scene = summary["scene"]
    print(
        f"scene: {'×'.join(map(str, scene['shape']))} voxels (z̃, ỹ, x̃), "
        f"--scene-margin {scene['margin_voxels']}: every ball with {scene['pad_voxels']} voxels "
        f"to spare (the default auto would be up to {scene['auto_margin_voxels']} a side)"
    )
    outputs = summary["outputs"]
    print(
        f"volume: {outputs['volume']}/volume.zarr   projections: {outputs['volume']}/projections.png"
    )
    print(f"calibration: {outputs['calibration']}   report: {outputs['calibration-report']}/")


def _command(args: argparse.Namespace) -> int:
    from zcam.config.errors import InputError
    from zcam.rig.workflows.demo import default_out, mask_file_settings, run_demo

    if args.mask_pitch_mm is not None and args.mask is None:
        raise InputError("--mask-pitch-mm: expected --mask FILE with it")
    mask = None if args.mask is None else mask_file_settings(args.mask, args.mask_pitch_mm)
    summary = run_demo(
        args.out or default_out(), quick=args.quick, progress=not args.quiet, mask=mask
    )
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam demo`."""
    parser = subparsers.add_parser(
        "demo",
        help="the whole job on the bundled simulated rig",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out", type=Path, help="output folder (default: ./zcam-demo, or -2, -3 … if taken)"
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_POSITIONS} positions, {QUICK_ITERATIONS} iterations",
    )
    parser.add_argument(
        "--mask",
        type=Path,
        metavar="FILE",
        help="another mask: a .toml with a [mask] table (zcam design-mask's mask.toml) or a PNG/TIFF "
        "of its cells (default: the rig's mseq-2-8)",
    )
    parser.add_argument(
        "--mask-pitch-mm",
        type=float,
        metavar="P",
        help="cell pitch of a --mask image (default 0.03)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=_command)
