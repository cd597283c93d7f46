"""The figures a reconstruction writes: projections.png and slices.png of a paper-size volume,
and a sweep's comparison.png of 8 of them. Prints figures; gates nothing.

    .venv/bin/python benchmarks/figures.py [--repeats 3] [--json]

The volume is the Cartesian size of a Fig. 5 reconstruction (64 × 151 × 227, z 5–10 mm): a
dim background with a few bright balls. Each figure is drawn and saved as `zcam reconstruct`
does (best of `--repeats`, after one untimed drawing that pays for matplotlib's imports). The
bound is a figure of the same size in pixels holding one image and nothing else, saved the same
way: what rasterizing and compressing that many pixels costs, timed in the same run; the
ratio is each figure's time over its bound.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from functools import partial
from pathlib import Path

import numpy as np
from printing import print_figures
from timing import best_time_s

from zcam.rig.storage import volume_figures

SHAPE = (64, 151, 227)


def paper_volume() -> tuple[np.ndarray, volume_figures.AxesMm]:
    rng = np.random.default_rng(0)
    volume = rng.random(SHAPE, dtype=np.float32) * 0.05
    for z, y, x in rng.integers(0, SHAPE, size=(5, 3)):
        volume[max(z - 2, 0) : z + 3, max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2] += 10.0
    axes_mm = (
        np.linspace(5.0, 10.0, SHAPE[0]),
        np.linspace(-4.3, 4.3, SHAPE[1]),
        np.linspace(-6.5, 6.5, SHAPE[2]),
    )
    return volume, axes_mm


def bound(path: Path, size_in: tuple[float, float], dpi: int, image: np.ndarray) -> None:
    """One image filling a figure of `size_in` inches, saved at `dpi`."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=size_in)
    axis = figure.add_axes((0.0, 0.0, 1.0, 1.0))
    axis.imshow(image, cmap=volume_figures.COLOURMAP, aspect="auto", interpolation="nearest")
    axis.set_axis_off()
    figure.savefig(path, dpi=dpi)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    volume, axes_mm = paper_volume()
    rows = [
        (f"run / setting {k}", volume_figures.max_projections(volume), axes_mm) for k in range(8)
    ]
    image = volume.max(axis=0)
    figures: dict[str, object] = {"cores": os.cpu_count(), "load_1min_before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        drawings = {
            "projections": (
                lambda: volume_figures.write_projections(
                    folder / "p.png", volume, axes_mm, "projections"
                ),
                ((15, 4.8), 110),
            ),
            "slices": (
                lambda: volume_figures.write_slices(folder / "s.png", volume, axes_mm, "slices"),
                ((18, 9), 90),
            ),
            "comparison_8_rows": (
                lambda: volume_figures.write_comparison(folder / "c.png", rows),
                ((15, 0.9 + 3.4 * len(rows)), 90),
            ),
        }
        for name, (draw, (size_in, dpi)) in drawings.items():
            seconds = best_time_s(draw, args.repeats)
            floor = best_time_s(partial(bound, folder / "b.png", size_in, dpi, image), args.repeats)
            figures[f"{name}_s"] = seconds
            figures[f"{name}_bound_s"] = floor
            figures[f"{name}_over_bound"] = seconds / floor
    figures["load_1min_after"] = os.getloadavg()[0]
    print_figures(figures, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
