"""Reconstruction core at the paper's size: kernel build, FFT operator cost, FISTA, memory.

Measurement and scene 64×114×171 (gaps 5–10 mm, 64 positions, pixel 0.0768 mm, depths
5–10 mm), kernel 127×227×341, mask mseq-2-8 at 0.03 mm. Prints figures; gates nothing.

    .venv/bin/python benchmarks/reconstruction.py [--json] [--iterations 50]

Figures: kernel build (cold, no cache) and cached load; the FFT size L; one forward+adjoint
pair and its ratio to four bare float32 rfftn/irfftn at L timed in the same run (best of
`--repeats`); the Lipschitz estimate (power iteration); `--iterations` FISTA iterations with the
plain step (1/L, the figure kept from before) and with the default deflated step (its
eigenvector setup included), with the 1-minute load average beside them; peak resident memory
(ru_maxrss).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.fft
from printing import print_figures
from timing import best_time_s

from zcam.recon.grids import MeasurementGrid, SceneGrid
from zcam.recon.kernel import kernel
from zcam.recon.masks import mask_from_name
from zcam.recon.operator import ConvolutionOperator
from zcam.recon.solvers import fista


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--iterations", type=int, default=50, help="FISTA iterations (50)")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (best of)")
    args = parser.parse_args(argv)

    measurement = MeasurementGrid.from_stack(5.0, 10.0, 64, 0.0768, (114, 171))
    scene = SceneGrid.for_measurement(measurement, 5.0, 10.0)
    mask = mask_from_name("mseq-2-8", 0.03)
    figures: dict[str, object] = {"workers": os.cpu_count()}

    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        values = kernel(mask, measurement, scene, falloff=True, cache_dir=Path(folder))
        figures["kernel_build_s"] = time.perf_counter() - start
        start = time.perf_counter()
        kernel(mask, measurement, scene, falloff=True, cache_dir=Path(folder))
        figures["kernel_cached_load_s"] = time.perf_counter() - start
    figures["kernel_shape"] = list(values.shape)

    start = time.perf_counter()
    op = ConvolutionOperator(values, scene.shape)
    figures["operator_setup_s"] = time.perf_counter() - start
    figures["fft_shape_L"] = list(op.fft_shape)
    del values

    rng = np.random.default_rng(0)
    volume = rng.random(op.input_shape, dtype=np.float32)
    measured = np.empty(op.output_shape, dtype=np.float32)
    back = np.empty(op.input_shape, dtype=np.float32)
    padded = rng.random(op.fft_shape, dtype=np.float32)

    def bare_ffts() -> None:
        for _ in range(2):
            spectrum = scipy.fft.rfftn(padded, workers=op.workers)
            scipy.fft.irfftn(spectrum, s=op.fft_shape, workers=op.workers, overwrite_x=True)

    def pair() -> None:
        op.forward(volume, out=measured)
        op.adjoint(measured, out=back)

    bare_s = best_time_s(bare_ffts, args.repeats)
    pair_s = best_time_s(pair, args.repeats)
    figures["four_bare_ffts_s"] = bare_s
    figures["forward_adjoint_pair_s"] = pair_s
    figures["pair_to_bare_ratio"] = pair_s / bare_s

    truth = np.zeros(op.input_shape, dtype=np.float32)
    truth.flat[rng.choice(truth.size, 200, replace=False)] = 1.0
    data = op.forward(truth)
    start = time.perf_counter()
    op.lipschitz()
    figures["lipschitz_s"] = time.perf_counter() - start
    figures["load_1min"] = os.getloadavg()[0]
    for step in ("lipschitz", "deflated"):
        result = fista(
            op,
            data,
            lambda_rel=1e-3,
            max_iterations=args.iterations,
            tol=0,
            progress=False,
            step=step,
        )
        figures[f"fista_{step}_iterations"] = result.iterations
        figures[f"fista_{step}_s"] = result.elapsed_s
        figures[f"fista_{step}_setup_s"] = result.setup_s
        figures[f"fista_{step}_final_objective"] = result.history["objective"][-1]
        figures[f"fista_{step}_final_residual"] = result.history["residual"][-1]
    figures["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    print_figures(figures, args.json, width=24)
    return 0


if __name__ == "__main__":
    sys.exit(main())
