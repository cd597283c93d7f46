"""`zcam import SOURCE --out RUN`: turn a z-stack taken elsewhere into a regular run folder.

    zcam import SOURCE --out RUN [--profile P] [--gaps-mm FILE | --useq FILE] [--pixel-pitch-mm P]
                [--flip-x] [--flip-y] [--transpose]
                [--mask NAME [--mask-pitch-mm P] | --mask-cells FILE --mask-pitch-mm P] [--json]

SOURCE is read by `zcam.rig.storage.importers` (OME-TIFF, multi-page TIFF, .npz, or a folder of frames).
The run is what `zcam acquire` writes (`zcam.rig.storage`): frames.zarr, journal.jsonl and run.json,
with status `completed`, a session of kind `import`, and an `imported` block naming the source,
its format, the sha256 of every file read and where each value came from. `zcam calibrate`,
`reconstruct`, `export` and `inspect` use it unchanged.

Where values come from, first found wins:
- gaps: `--gaps-mm FILE` (a folder's `file,gap_mm` CSV, else one gap per line); the z
  positions (µm) of `--useq FILE`, the useq-schema MDASequence that took the stack (a
  pymmcore-plus MDA's OME-TIFF, from its OMETiffWriter, records none; `zcam plan --useq` writes
  one), through the profile's D = D0 + g·s; the source's gaps; the source's stage readings (OME
  `PositionZ`) through the geometry;
- pixel pitch: `--pixel-pitch-mm`; the source; an explicitly given `--profile`. The default
  profile's pitch is never taken, since nothing ties it to foreign frames;
- mask: `--mask NAME` or `--mask-cells FILE` (.npy, .png, .tif); the source's `mask_cells`; an
  explicitly given `--profile`'s mask. The default profile's mask is never taken, for the same
  reason. Cells are copied into the run as `mask_cells.tif` (transmission = value / max) and the
  run's profile points at it with a path relative to the run folder;
- everything else: the profile (default: the bundled `sim`), less its `[sim]` block.

A source lacking gaps, a pixel pitch or a mask is refused in one line naming all it lacks (for
an .npz, the keys it lacks and the keys it has).

The stored frames are in ascending gap, oriented so that rows grow with +y and columns with +x
(DESIGN.md §2): `--transpose` swaps the source's rows and columns, then `--flip-x` reverses
columns and `--flip-y` rows. Each frame's stage read-back is the source's stage reading, or
s = (D − D0)/g for a source that gives gaps, so calibrations evaluated at read-backs agree with
the gaps. Frames keep their dtype (float64 becomes float32).

Nothing is left half-written: the run is built in a temporary sibling folder and renamed to RUN
only when complete, after every source file has been hashed again and found unchanged; any
failure removes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DEFAULT_PROFILE = "sim"


def _command(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.import_stack import import_stack, import_summary

    run = import_stack(
        args.source,
        args.out,
        profile=args.profile,
        gaps_mm_file=args.gaps_mm,
        pixel_pitch_mm=args.pixel_pitch_mm,
        flip_x=args.flip_x,
        flip_y=args.flip_y,
        transpose=args.transpose,
        mask=args.mask,
        mask_cells_file=args.mask_cells,
        mask_pitch_mm=args.mask_pitch_mm,
        useq_file=args.useq,
    )
    summary = import_summary(run)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    low, high = summary["gap_range_mm"]
    rows, cols = summary["frame_shape"]
    print(
        f"{summary['out']}: {summary['frames']} frames {rows}×{cols} {summary['dtype']} from "
        f"{summary['source']} ({summary['format']}), gaps {low:.4f}–{high:.4f} mm, "
        f"pixel pitch {summary['pixel_pitch_mm']} mm"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam import`."""
    parser = subparsers.add_parser(
        "import",
        help="turn a z-stack taken elsewhere (OME-TIFF, TIFF, .npz, folder) into a run",
        description=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", help="OME-TIFF, multi-page TIFF, .npz, or a folder of frames")
    parser.add_argument("--out", required=True, help="run folder to create (must not exist)")
    parser.add_argument(
        "--profile", help=f"bundled profile name or .toml path (default: {DEFAULT_PROFILE})"
    )
    parser.add_argument(
        "--gaps-mm",
        type=Path,
        metavar="FILE",
        help="CSV of gaps in mm, one per frame (a folder: rows of file name, gap)",
    )
    parser.add_argument(
        "--useq",
        type=Path,
        metavar="FILE",
        help="the MDASequence (useq-schema JSON) that took the stack: its z positions",
    )
    parser.add_argument("--pixel-pitch-mm", type=float, metavar="P", help="sensor pixel pitch")
    parser.add_argument("--flip-x", action="store_true", help="reverse the columns")
    parser.add_argument("--flip-y", action="store_true", help="reverse the rows")
    parser.add_argument("--transpose", action="store_true", help="swap rows and columns first")
    masks = parser.add_mutually_exclusive_group()
    masks.add_argument("--mask", metavar="NAME", help="bundled mask: mseq-2-N, pinhole, …")
    masks.add_argument(
        "--mask-cells", type=Path, metavar="FILE", help="mask cells: .npy, .png or .tif"
    )
    parser.add_argument("--mask-pitch-mm", type=float, metavar="P", help="mask cell pitch")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=_command)
