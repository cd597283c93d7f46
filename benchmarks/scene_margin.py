"""The scene margins of `zcam reconstruct` at the README's Python example: the time per FISTA
iteration of `--scene-margin 0` (the measurement's extent), `auto` (the default: the field the
measurement constrains well) and `full` (every point whose shadow reaches the sensor, the
default before issue 24), and one whole `reconstruct` + `write` of each, as a user waits for it.
Prints figures; gates nothing.

    .venv/bin/python benchmarks/scene_margin.py [--iterations 10] [--repeats 3] [--json]

The runs are the README's: `sim-point` (calibration), `sim` (the five balls), 64 frames of
114 × 171 pixels, calibrated. The iterations are timed on the assembled problem, setup excluded,
each margin in turn and the round repeated (best of `--repeats`, so a load change hits all
three); the ratio is each margin's time over margin 0's, timed in the same rounds. The whole
reconstructions run once each, after an untimed one that pays for the first calls, with an empty
kernel cache (`ZCAM_CACHE_DIR` set to a temporary folder), as on a first run: kernel, eigenvalue
setup, 50 iterations, Cartesian resampling and the figures.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from printing import print_figures

MARGINS = (0, "auto", "full")


def readme_runs(folder: Path) -> tuple[Path, Path]:
    """(scene run, calibration file) as the README's Python example makes them."""
    import zcam

    zcam.acquire("sim-point", folder / "cal-run", progress=False)
    calibration = zcam.calibrate(folder / "cal-run", source_depth_mm=100)
    calibration.write(folder / "calibration.json")
    zcam.acquire("sim", folder / "scene-run", progress=False)
    return folder / "scene-run", folder / "calibration.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10, help="timed iterations (10)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds (best of)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        os.environ["ZCAM_CACHE_DIR"] = str(folder / "cache")
        from zcam.config.recon import ReconOptions
        from zcam.recon.reconstruct import problem_from_plan, solve_problem
        from zcam.rig.workflows.reconstruct import load_frames, prepare, reconstruct

        run, calibration = readme_runs(folder)
        # Untimed: the first reconstruction in a process pays for imports and first calls; its
        # kernel and eigenpairs go to a cache of their own, so every timed run starts cold.
        os.environ["ZCAM_CACHE_DIR"] = str(folder / "warm-up-cache")
        reconstruct(run, calibration, scene_margin=0, iterations=1, progress=False).write(
            folder / "warm-up"
        )
        os.environ["ZCAM_CACHE_DIR"] = str(folder / "cache")
        figures: dict[str, object] = {
            "cores": os.cpu_count(),
            "load_1min_before": os.getloadavg()[0],
        }
        for margin in MARGINS:
            start = time.perf_counter()
            result = reconstruct(run, calibration, scene_margin=margin, progress=False)
            result.write(folder / f"volume-{margin}")
            figures[f"margin_{margin}_scene"] = "×".join(map(str, result.summary["scene_shape"]))
            figures[f"margin_{margin}_cartesian"] = "×".join(map(str, result.volume.shape))
            figures[f"margin_{margin}_reconstruct_and_write_s"] = time.perf_counter() - start
        problems = {}
        for margin in MARGINS:
            setup = prepare(run, calibration, ReconOptions(scene_margin=margin))
            problems[margin] = problem_from_plan(
                load_frames(setup), setup.geometry, setup.mask, setup.plan
            )
            figures[f"margin_{margin}_fft_shape"] = "×".join(map(str, setup.plan.fft_shape))
        best = dict.fromkeys(MARGINS, math.inf)
        for _ in range(args.repeats):
            for margin, problem in problems.items():
                solved = solve_problem(problem, iterations=args.iterations, progress=False)
                iterations_s = solved.result.elapsed_s - solved.result.setup_s
                best[margin] = min(best[margin], iterations_s / solved.result.iterations)
        for margin in MARGINS:
            figures[f"margin_{margin}_iteration_s"] = best[margin]
            figures[f"margin_{margin}_over_margin_0"] = best[margin] / best[0]
            figures[f"margin_{margin}_whole_over_margin_0"] = (
                figures[f"margin_{margin}_reconstruct_and_write_s"]
                / figures["margin_0_reconstruct_and_write_s"]
            )
        figures["load_1min_after"] = os.getloadavg()[0]
    print_figures(figures, args.json, width=36)
    return 0


if __name__ == "__main__":
    sys.exit(main())
