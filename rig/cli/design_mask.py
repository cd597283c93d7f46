"""`zcam design-mask --out DIR`: design a mask for a rig's 3D resolution (paper §6).

Searches binary masks of the given cell size for the lowest expected Wiener reconstruction
error over the band of the 3D spectrum the rig reaches (docs/DESIGN.md §3), under the open-area
bounds and the smallest feature. The rig is --profile's (sensor, plan gaps, recon depths; its
mask's pitch and cells are the defaults) or the paper's Fig. 5 rig with mseq-2-8's 255 × 255
cells of 0.03 mm, with any number given here on top. DIR gets cells.npy, cells.png (one pixel
per cell), mask.svg (mm), mask.toml (a [mask] table of kind "file") and report.json with
cost.png, spectrum.png and mtf.png. A summary (the cost against mseq-2-8's and every library
mask's) goes to stdout, or report.json with --json; progress to stderr unless -q. An
interrupted design continues with --resume. Invalid options are refused before any work, one
line per field (exit 2); the options are `zcam.config.design.DesignSettings`' fields.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _pair(kind: Callable[[str], Any]) -> Callable[[str], tuple[Any, Any]]:
    """An argparse type for `A,B` (or one value `A`, meaning `A,A`)."""

    def parse(text: str) -> tuple[Any, Any]:
        parts = [part.strip() for part in text.split(",")]
        if len(parts) == 1:
            parts *= 2
        if len(parts) != 2:
            raise argparse.ArgumentTypeError(f"expected A,B, got {text!r}")
        try:
            return kind(parts[0]), kind(parts[1])
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}") from None

    parse.__name__ = f"pair of {kind.__name__}"
    return parse


OPTIONS = {
    "pixel_pitch_mm": "pixel_pitch_mm",
    "sensor": "sensor_shape",
    "positions": "n_positions",
    "pitch_mm": "pitch_mm",
    "cells": "cells",
    "min_feature_mm": "min_feature_mm",
    "open_area": "open_area",
    "structure": "structure",
    "levels": "levels",
    "dynamic_range_db": "dynamic_range_db",
    "lit_voxels": "lit_voxels",
    "window": "window",
    "start": "start",
    "seed": "seed",
    "starts": "starts",
    "iterations": "iterations",
    "moves": "moves",
}
"""Command-line destinations and the `design_mask` keyword each sets."""


def _options(args: argparse.Namespace) -> dict[str, Any]:
    options = {keyword: getattr(args, dest) for dest, keyword in OPTIONS.items()}
    if args.gaps_mm is not None:
        options["gap_near_mm"], options["gap_far_mm"] = args.gaps_mm
    if args.depths_mm is not None:
        options["depth_near_mm"], options["depth_far_mm"] = args.depths_mm
    if args.falloff:
        options["falloff"] = True
    return options


def _print_summary(report: dict[str, Any], folder: Path) -> None:
    design = report["design"]
    print(
        f"design ({report['settings']['structure']}, {report['settings']['levels']}): {design['summary']}"
    )
    print("mask                 cost / mseq-2-8's   worst-case |K|   open area")
    for name, entry in {"design": design, **report["comparison"]}.items():
        print(
            f"{name:20s} {entry['relative_to_mseq_2_8']:17.4f}   {entry['worst_case_abs_k']:14.4g}"
            f"   {entry['open_area']:9.3f}"
        )
    search = report["search"]
    print(
        f"search: {search['starts']} starts, {search['iterations']} gradient iterations, "
        f"{search['moves']} moves, "
        f"{search['evaluations']} cost evaluations in {search['seconds']:.1f} s"
    )
    print(f"outputs in {folder}/: {', '.join(report['outputs'])}, report.json")


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.storage.output_folders import check_output_folder

    out = check_output_folder(
        args.out, option="--out", overwrite=args.overwrite, resume=args.resume
    )
    from zcam.rig.workflows.design_mask import design_mask

    result = design_mask(
        out,
        profile=args.profile,
        resume=args.resume,
        overwrite=args.overwrite,
        **_options(args),
    )
    if args.json:
        print(json.dumps(result.report, indent=2))
    else:
        _print_summary(result.report, result.folder)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam design-mask`."""
    parser = subparsers.add_parser(
        "design-mask",
        help="design a mask for a rig's 3D resolution (cells, PNG, SVG, profile snippet)",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder (required)")
    parser.add_argument(
        "--profile",
        help="the rig (sensor, gaps, depths) and the mask's pitch and cells as defaults (name or "
        ".toml path; default: the paper's Fig. 5 rig, mseq-2-8's 255 × 255 cells of 0.03 mm)",
    )
    rig = parser.add_argument_group("rig (default: --profile's, else the paper's Fig. 5)")
    rig.add_argument("--pixel-pitch-mm", type=float, help="sensor pixel pitch (mm)")
    rig.add_argument("--sensor", type=_pair(int), metavar="ROWS,COLS", help="sensor pixels")
    rig.add_argument("--gaps-mm", type=_pair(float), metavar="NEAR,FAR", help="gap range (mm)")
    rig.add_argument(
        "--positions", type=int, metavar="N", help="stack positions (uniform in 1/gap)"
    )
    rig.add_argument(
        "--depths-mm", type=_pair(float), metavar="NEAR,FAR", help="scene depth range (mm)"
    )
    mask = parser.add_argument_group("mask")
    mask.add_argument("--pitch-mm", type=float, help="cell size (mm; default 0.03)")
    mask.add_argument(
        "--cells", type=_pair(int), metavar="ROWS,COLS", help="cells (default 255,255)"
    )
    mask.add_argument(
        "--min-feature-mm", type=float, help="smallest feature, whole cells (default: one cell)"
    )
    mask.add_argument(
        "--open-area", type=_pair(float), metavar="MIN,MAX", help="open fraction (default 0.4,0.6)"
    )
    mask.add_argument(
        "--structure",
        choices=["separable", "general"],
        help="separable: cells = (1 + s tᵀ)/2 of two ±1 sequences (fast, the default); general: "
        "any cells",
    )
    mask.add_argument("--levels", choices=["binary", "grey"], help="binary (default) or grey cells")
    cost = parser.add_argument_group("cost")
    cost.add_argument(
        "--dynamic-range-db",
        type=float,
        help="noise below the brightest measurement (default 71.95)",
    )
    cost.add_argument(
        "--lit-voxels",
        type=float,
        help="lit voxels of the scene the noise is set for (default 300)",
    )
    cost.add_argument(
        "--falloff", action="store_true", help="the fall-off kernel m(α/σ)/σ² (default: m(α/σ))"
    )
    cost.add_argument(
        "--window",
        choices=["hann", "none"],
        help="hann: the analysis spectrum, as zcam analyze shows it (default); none: the "
        "reconstruction operator's",
    )
    search = parser.add_argument_group("search")
    search.add_argument("--start", choices=["random", "mseq"], help="start (default random)")
    search.add_argument("--seed", type=int, help="the starts' seed (default 0)")
    search.add_argument("--starts", type=int, help="seeded starts; the best is kept (default 8)")
    search.add_argument("--iterations", type=int, help="gradient iterations per start (default 30)")
    search.add_argument("--moves", type=int, help="discrete moves at most (default 100)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the interrupted design of --out"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace --out (and any unfinished design of it)"
    )
    parser.add_argument("--json", action="store_true", help="print report.json to stdout")
    parser.set_defaults(func=_command)
