"""Time to solution on the Fig. 5 stack (issue 14, part 2). Prints figures; gates nothing.

    .venv/bin/python benchmarks/time_to_solution.py [--reference-iterations 2000]
        [--model resampled|sensor] [--variants lipschitz,deflated,deflated+restart] [--json]
        [--references PREVIOUS.json]

The independent fixture's mseq-2-8 stack (../shared/fixtures/fig5/mseq-2-8.npz, 64 × 114 ×
171, its noise added with a seeded RNG) is reconstructed on the scene of the measurement
(64 × 114 × 171, no margin), λ_rel 0.003 (the default). The reference objective is the lower
of plain FISTA (step 1/L, L = 1.01·λ₁) and the deflated step (rank 8) after
`--reference-iterations`.
For each variant: the iterations and the wall time (setup — eigenvalues — included) until the
objective is within 1e-3 (relative) of each reference — plain FISTA's 2000-iteration objective,
and the best of the 2000-iteration runs — and how many times fewer iterations than plain FISTA
that is (where plain never gets there, against the 2000 it ran). With `--references`, the
reference objectives come from an earlier run's output and only the deflated step is timed (to
plain FISTA's 2000-iteration objective). Whether every ball is within 1 voxel laterally and 2
axially (`recon.evaluate.locate_points`, as tests/test_paper_fig5.py checks) when the deflated
step reaches each reference, and after 50 iterations (both). Then the plain figure: 50 FISTA iterations, with the 1-minute
load average beside it. All of that runs cold: the kernel cache (`$ZCAM_CACHE_DIR`) is a fresh
folder with a cap of 0, so no run finds the eigenpairs of another. Last, `deflated_warm`: the
same time to 1e-3 when the eigenpairs of the operator are in the disk cache (as for the next
run of a time series, or a sweep's next λ), after one run that put them there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from printing import print_figures

from zcam.recon.evaluate import locate_points
from zcam.recon.masks import Mask
from zcam.recon.reconstruct import ModelPath, StackGeometry, build_problem
from zcam.recon.solvers import Fista, l1_norm, prox_nonnegative_l1, run

FIXTURE = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "fig5"
LAMBDA_REL = 0.003
RANK = 8
TARGET = 1e-3


def problem(model: str):
    fixture = dict(
        np.load(Path(os.environ.get("ZCAM_FIXTURES", FIXTURE.parent)) / "fig5" / "mseq-2-8.npz")
    )
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, float(fixture["noise_sigma"]), fixture["frames"].shape)
    frames = (fixture["frames"] + noise).astype(np.float32)
    mask = Mask(fixture["mask_cells"].astype(float), float(fixture["mask_pitch_mm"]), "mseq-2-8")
    geometry = StackGeometry.ideal(fixture["gaps_mm"], float(fixture["pixel_pitch_mm"]))
    built = build_problem(
        frames, geometry, mask, depth_near_mm=5.0, depth_far_mm=10.0, model=ModelPath(model)
    )
    return built, fixture["sphere_centres_mm"]


def solve(built, variant: str, iterations: int, callback=None):
    """A fresh operator eigen-cache per run, so each variant pays for its own setup (and its
    operator's fingerprint, as a new process would)."""
    built.operator._lipschitz.clear()
    built.operator._eigenpairs.clear()
    built.operator._fingerprint = None
    step, _, restart = variant.partition("+")
    method = Fista(
        built.operator,
        built.data,
        LAMBDA_REL,
        name="fista",
        prox=prox_nonnegative_l1,
        penalty=l1_norm,
        step=step,
        restart=restart == "restart",
        rank=RANK,
    )
    start = time.perf_counter()
    stamps: list[float] = []

    def record(iteration, state):
        stamps.append(time.perf_counter() - start)
        return callback(iteration, state) if callback else None

    result = run(method, max_iterations=iterations, tol=0, callback=record, progress=False)
    return result, stamps, method


def balls(volume, scene, centres) -> dict[str, object]:
    """Every ball within 1 voxel laterally and 2 axially, and the offsets (z̃, ỹ, x̃)."""
    reports = locate_points(volume, scene, centres)
    return {
        "all_found": all(r.within(lateral_voxels=1, axial_voxels=2) for r in reports),
        "offsets_voxels": [[round(o, 2) for o in r.offset_voxels] for r in reports],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-iterations", type=int, default=2000)
    parser.add_argument("--model", default="resampled", choices=["resampled", "sensor"])
    parser.add_argument("--variants", default="lipschitz,deflated,deflated+restart")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--references",
        type=Path,
        help="a previous run's --json output: take its reference objectives instead of "
        "running the 2000-iteration references again (the problem is seeded, so they repeat)",
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        os.environ["ZCAM_CACHE_DIR"] = cache
        os.environ["ZCAM_CACHE_MAX_MB"] = "0"
        figures = measure(args)
    print_figures(figures, args.json)
    return 0


def to_level(built, variant: str, level: float, limit: int):
    """Run `variant` until the objective is at or below `level` (at most `limit` iterations)."""
    return solve(built, variant, limit, callback=lambda k, state: state.report.objective <= level)


def warm(built, level: float, limit: int) -> dict[str, object]:
    """Time to `level` with the eigenpairs in the disk cache (a first run stores them)."""
    del os.environ["ZCAM_CACHE_MAX_MB"]
    solve(built, "deflated", 1)
    result, stamps, _ = to_level(built, "deflated", level, limit)
    return {
        "setup_s": result.setup_s,
        "iterations_to_1e-3_of_plain_2000": result.iterations,
        "seconds_to_1e-3_of_plain_2000": stamps[-1],
    }


def reference_runs(built, args: argparse.Namespace, figures: dict[str, object]) -> dict:
    """Both 2000-iteration runs, the reference objectives, and every variant's times to them."""
    runs = {
        variant: solve(built, variant, args.reference_iterations)
        for variant in ("lipschitz", "deflated")
    }
    references = {
        "plain_2000": runs["lipschitz"][0].history["objective"][-1],
        "best_2000": min(min(r.history["objective"]) for r, _, _ in runs.values()),
    }
    for variant in args.variants.split(","):
        if variant not in runs:
            level = references["best_2000"] * (1 + TARGET)
            runs[variant] = to_level(built, variant, level, args.reference_iterations)
        result, stamps, method = runs[variant]
        objective = np.array(result.history["objective"])
        entry: dict[str, object] = {
            "setup_s": result.setup_s,
            "objective_after_all": result.history["objective"][-1],
            "restarts": method.restarts,
            "backtracks": method.backtracks,
        }
        for name, value in references.items():
            reached = np.nonzero(objective <= value * (1 + TARGET))[0]
            iterations = int(reached[0]) + 1 if reached.size else None
            entry[f"iterations_to_1e-3_of_{name}"] = iterations
            entry[f"seconds_to_1e-3_of_{name}"] = stamps[iterations - 1] if iterations else None
        figures[variant] = entry
    for name in references:
        key = f"iterations_to_1e-3_of_{name}"
        plain = figures["lipschitz"][key] or args.reference_iterations
        for variant in args.variants.split(","):
            entry = figures[variant]
            if entry[key]:
                entry[f"fewer_iterations_than_plain_{name}"] = plain / entry[key]
    return references


def measure(args: argparse.Namespace) -> dict[str, object]:
    built, centres = problem(args.model)
    figures: dict[str, object] = {
        "cores": os.cpu_count(),
        "model": args.model,
        "scene_shape": list(built.scene.shape),
        "fft_shape": list(
            getattr(built.operator, "fft_shape", None) or built.operator.inner.fft_shape
        ),
    }
    values, _ = built.operator.top_eigenpairs(8)
    figures["eigenvalues_over_top"] = [float(f"{v:.3g}") for v in values / values[0]]
    if args.references:
        previous = json.loads(args.references.read_text(encoding="utf-8"))
        references = previous["reference_objectives"]
        figures["reference_objectives_from"] = str(args.references)
        plain_level = references["plain_2000"] * (1 + TARGET)
        result, stamps, _ = to_level(built, "deflated", plain_level, args.reference_iterations)
        figures["deflated"] = {
            "setup_s": result.setup_s,
            "iterations_to_1e-3_of_plain_2000": result.iterations,
            "seconds_to_1e-3_of_plain_2000": stamps[-1],
        }
    else:
        references = reference_runs(built, args, figures)
    figures["reference_objectives"] = references
    for name in references:
        reached, _, _ = to_level(
            built, "deflated", references[name] * (1 + TARGET), args.reference_iterations
        )
        figures[f"balls_at_1e-3_of_{name}_deflated"] = balls(reached.volume, built.scene, centres)
    load = os.getloadavg()[0]
    for variant in ("lipschitz", "deflated"):
        result, _, _ = solve(built, variant, 50)
        figures[f"{variant}_50_iterations_s"] = result.elapsed_s
        figures[f"{variant}_50_iterations_setup_s"] = result.setup_s
        figures[f"balls_at_50_{variant}"] = balls(result.volume, built.scene, centres)
    figures["load_1min"] = [load, os.getloadavg()[0]]
    plain_level = references["plain_2000"] * (1 + TARGET)
    figures["deflated_warm"] = warm(built, plain_level, args.reference_iterations)
    figures["load_1min_after_warm"] = os.getloadavg()[0]
    return figures


if __name__ == "__main__":
    sys.exit(main())
