"""Full-size sensors: the estimate against a measured `zcam reconstruct`, and the cost of one
iteration against bare FFTs at the same L (issue 14, part 1). Prints figures; gates nothing.

    .venv/bin/python benchmarks/large_sensor.py [--iterations 4] [--scene-margin auto] [--json]

A 64-frame stack of 1024 × 1280 pixels (0.0768 mm, gaps 5–10 mm uniform in 1/gap; an
mseq-2-8 mask at 0.03 mm; a few point shadows on a dim uniform background) is written as an
.npz, imported (`zcam import`), given an ideal calibration (`zcam calibrate --ideal`), and
reconstructed as a subprocess with `zcam reconstruct --bin 2 --solver fista` (512 × 640 binned
frames). Figures: the estimate the command prints (peak memory, time) against the child's peak
resident memory (ru_maxrss) and wall time; the time of one FISTA iteration from the summary
((solver_s − solver_setup_s) / iterations) against four bare float32 rfftn/irfftn at that L,
timed in this process after the child has exited (best of `--repeats`); and the `--dry-run`
estimate of the unbinned 1024 × 1280 stack.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.fft
from printing import print_figures

from zcam.recon.grids import inverse_gaps_mm

SHAPE = (1024, 1280)
N_FRAMES = 64
PITCH_MM = 0.0768


def zcam(*argv: object, capture: bool = True) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "zcam", *map(str, argv)]
    return subprocess.run(command, check=True, capture_output=capture, text=True)


def make_run(folder: Path) -> tuple[Path, Path]:
    """A synthetic full-size stack as a run with an ideal calibration."""
    rng = np.random.default_rng(0)
    gaps = inverse_gaps_mm(5.0, 10.0, N_FRAMES)
    rows, cols = SHAPE
    frames = np.empty((N_FRAMES, rows, cols), dtype=np.float32)
    y, x = np.mgrid[:rows, :cols]
    for k, gap in enumerate(gaps):
        frame = np.full(SHAPE, 0.05, dtype=np.float32)
        for cy, cx in ((300, 400), (700, 900), (512, 640)):
            shift = int(40 * (gap - 7.5))
            frame += ((np.abs(y - cy - shift) < 60) & (np.abs(x - cx + shift) < 60)).astype(
                np.float32
            )
        frames[k] = frame + 0.01 * rng.standard_normal(SHAPE).astype(np.float32)
    np.savez(folder / "stack.npz", frames=frames, gaps_mm=gaps, pixel_pitch_mm=PITCH_MM)
    del frames
    run, calibration = folder / "run", folder / "calibration.json"
    zcam(
        "-q",
        "import",
        folder / "stack.npz",
        "--out",
        run,
        "--mask",
        "mseq-2-8",
        "--mask-pitch-mm",
        "0.03",
    )
    (folder / "stack.npz").unlink()
    zcam("-q", "calibrate", run, "--ideal", "--out", calibration)
    return run, calibration


def bare_ffts_s(fft_shape: list[int], repeats: int) -> float:
    padded = np.random.default_rng(1).random(fft_shape, dtype=np.float32)
    workers = os.cpu_count()
    best = float("inf")
    for _ in range(repeats + 1):
        start = time.perf_counter()
        for _ in range(2):
            spectrum = scipy.fft.rfftn(padded, workers=workers)
            scipy.fft.irfftn(spectrum, s=fft_shape, workers=workers, overwrite_x=True)
            del spectrum
        best = min(best, time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=4, help="FISTA iterations (4)")
    parser.add_argument("--scene-margin", default="auto", help="passed to zcam reconstruct")
    parser.add_argument("--repeats", type=int, default=2, help="bare FFT repeats (best of)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    figures: dict[str, object] = {"cores": os.cpu_count(), "load_1min": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        start = time.perf_counter()
        run, calibration = make_run(folder)
        figures["setup_s"] = time.perf_counter() - start
        common = [
            "-q",
            "reconstruct",
            run,
            "--calibration",
            calibration,
            "--solver",
            "fista",
            "--scene-margin",
            args.scene_margin,
        ]
        full = json.loads(zcam(*common, "--dry-run", "--json").stdout)
        figures["full_1024x1280_estimate"] = {
            "peak_GB": full["estimate"]["peak_bytes"] / 1e9,
            "time_s": full["estimate"]["time_s"],
            "fft_shape": full["estimate"]["fft_shape"],
            "scene_shape": full["estimate"]["scene_shape"],
            "available_GB": full["available_bytes"] / 1e9,
        }
        start = time.perf_counter()
        result = zcam(
            *common, "--bin", "2", "--iters", args.iterations, "--out", folder / "volume", "--json"
        )
        wall_s = time.perf_counter() - start
        peak_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        summary = json.loads(result.stdout)
        estimate = summary["estimate"]
        timings = summary["timings_s"]
        iteration_s = (timings["solver_s"] - timings["solver_setup_s"]) / summary["iterations"]
        figures.update(
            binned_scene_shape=summary["scene_shape"],
            binned_fft_shape=estimate["fft_shape"],
            estimate_peak_GB=estimate["peak_bytes"] / 1e9,
            measured_peak_rss_GB=peak_rss / 1e9,
            rss_over_estimate=peak_rss / estimate["peak_bytes"],
            estimate_time_s=estimate["time_s"],
            measured_wall_s=wall_s,
            measured_total_s=timings["total_s"],
            iterations=summary["iterations"],
            iteration_s=iteration_s,
            estimate_iteration_s=estimate["iteration_s"],
            solver_setup_s=timings["solver_setup_s"],
            kernel_s=timings["kernel_s"],
        )
        bare_s = bare_ffts_s(estimate["fft_shape"], args.repeats)
        figures["four_bare_ffts_s"] = bare_s
        figures["iteration_to_bare_ratio"] = iteration_s / bare_s
    print_figures(figures, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
