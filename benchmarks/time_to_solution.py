"""Time to solution on the Fig. 5 stack against the true minimum (issues 14 and 28). Prints
figures; gates nothing.

    .venv/bin/python benchmarks/time_to_solution.py [--reference-iterations 400 | --l1-minimum F]
        [--budget 1500] [--variants sparsa,fista,fista-rank16,fista-plain,admm]
        [--tv-variants admm-tv,tv] [--tv-budget 1000] [--tv-reference-iterations 800]
        [--no-warm-starts | --only-warm-starts [--warm-start-iterations 2400]] [--json]

The independent fixture's mseq-2-8 stack (../shared/fixtures/fig5/mseq-2-8.npz, 64 × 114 ×
171, its noise added with a seeded RNG) is reconstructed on the resampled model and the scene
of the measurement (64 × 114 × 171, no margin; FFT size L 128 × 240 × 360), λ_rel 0.003 for
L1 and 3e-4 for TV (the defaults).

The reference is the minimum: the lowest objective any run reaches, where the run that reaches
it (SpaRSA for L1, the first of `--tv-variants` for TV) is run for `--reference-iterations`
(`--tv-reference-iterations`), then for twice as many, and so on until doubling lowers its
objective by less than 1e-5 relative (at most three doublings for L1, one for TV, whose
iterations cost more; `converged` says whether it got there; `--l1-minimum` takes the L1 one
from an earlier run, to time the variants alone). For each variant: the iterations and the
wall time until its objective is within 1e-3 (relative) of that minimum (setup, eigenvalues
included; every run cold: the kernel cache is a fresh folder with a cap of 0), each also as a count of forward+adjoint pairs: of the median pair
timed during that run, one after every 10th iteration, off its clock (`pair_s_during`; this
machine's pair drifts by ±25 % within a minute), and of the pair timed before the variants
(best of 5 after 3 untimed, `pairs_of_pair_before`; the same figure after them shows how the
machine's load moved meanwhile). A variant that does not get there within `--budget`
iterations says so.
Variants: `sparsa` (the default: Barzilai–Borwein steps in the rank-8 deflated metric),
`sparsa-rank16`, `fista` (the deflated step, rank 8), `fista-rank16`, `fista-plain` (step 1/L),
`admm` (L1); for TV `admm-tv` and `tv` (FISTA with the FGP prox).

Warm starts across a sweep's λ values (`--no-warm-starts` skips them): λ_rel 0.006, 0.003 and
0.0015 solved one after another by SpaRSA, each from zero and each from the previous λ's
solution, with the pairs to within 1e-3 of that λ's own minimum (a long run at each λ: the
doubling rule, or one run of `--warm-start-iterations`; `--only-warm-starts` skips the rest).
Whether every ball is within 1 voxel laterally and 2 axially (`recon.evaluate.locate_points`,
as tests/test_paper_fig5.py checks) at the default's first iterate within 1e-3 of the minimum.
The 1-minute load average is printed before and after. Each solve is announced on stderr as it
starts (the default run takes over an hour on 2 loaded cores).
"""

from __future__ import annotations

import argparse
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
from zcam.recon.registry import solver_spec

FIXTURE = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "fig5"
LAMBDA_REL = {"l1": 0.003, "tv": 0.0003}
TARGET = 1e-3
DOUBLING_RTOL = 1e-5
MAX_DOUBLINGS = 3
VARIANTS = {
    "sparsa": ("sparsa", {"rank": 8}),
    "sparsa-rank16": ("sparsa", {"rank": 16}),
    "fista": ("fista", {"rank": 8}),
    "fista-rank16": ("fista", {"rank": 16}),
    "fista-plain": ("fista", {"step": "lipschitz"}),
    "admm": ("admm", {}),
    "admm-tv": ("admm-tv", {}),
    "tv": ("tv", {}),
}
SWEEP_LAMBDAS = (0.006, 0.003, 0.0015)
PAIR_EVERY = 10


def problem():
    folder = Path(os.environ.get("ZCAM_FIXTURES", FIXTURE.parent)) / "fig5"
    fixture = dict(np.load(folder / "mseq-2-8.npz"))
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, float(fixture["noise_sigma"]), fixture["frames"].shape)
    frames = (fixture["frames"] + noise).astype(np.float32)
    mask = Mask(fixture["mask_cells"].astype(float), float(fixture["mask_pitch_mm"]), "mseq-2-8")
    geometry = StackGeometry.ideal(fixture["gaps_mm"], float(fixture["pixel_pitch_mm"]))
    built = build_problem(
        frames, geometry, mask, depth_near_mm=5.0, depth_far_mm=10.0, model=ModelPath.RESAMPLED
    )
    return built, fixture["sphere_centres_mm"]


def pair_s(op, repeats: int = 5, warmup: int = 3) -> float:
    """The best of `repeats` forward+adjoint pairs after `warmup` untimed ones (the first
    transforms of a process run up to 1.7 times slower, which would shrink every count)."""
    x = np.random.default_rng(0).random(op.input_shape).astype(np.float32)
    image = np.empty(op.output_shape, dtype=np.float32)
    back = np.empty(op.input_shape, dtype=np.float32)
    for _ in range(warmup):
        op.adjoint(op.forward(x, out=image), out=back)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        op.forward(x, out=image)
        op.adjoint(image, out=back)
        best = min(best, time.perf_counter() - start)
    return best


def cold(op) -> None:
    """Forget the operator's eigenvalues and fingerprint, as a new process would."""
    op._lipschitz.clear()
    op._eigenpairs.clear()
    op._fingerprint = None


def solve(built, variant: str, penalty: str, iterations: int, level=None, pairs=None, **extra):
    """Run a variant cold; stop at `level` if given. Returns (result, seconds per iteration
    from the start). `pairs`: a list that receives a pair timed after every `PAIR_EVERY`-th
    iteration, off the solve's clock."""
    name, options = VARIANTS[variant]
    lambda_rel = extra.pop("lambda_rel", LAMBDA_REL[penalty])
    print(
        f"time_to_solution: {variant} ({penalty}, λ_rel {lambda_rel:g}), "
        f"up to {iterations} iterations",
        file=sys.stderr,
        flush=True,
    )
    cold(built.operator)
    stamps: list[float] = []
    paused = 0.0
    start = time.perf_counter()

    def record(iteration, state):
        nonlocal paused
        stamps.append(time.perf_counter() - start - paused)
        if pairs is not None and iteration % PAIR_EVERY == 0:
            begin = time.perf_counter()
            pairs.append(pair_s(built.operator, repeats=1, warmup=0))
            paused += time.perf_counter() - begin
        return level is not None and state.report.objective <= level

    result = solver_spec(name).solve(
        built.operator,
        built.data,
        lambda_rel=lambda_rel,
        max_iterations=iterations,
        tol=0.0,
        callback=record,
        progress=False,
        **options,
        **extra,
    )
    return result, stamps


def minimum(
    built,
    variants: list[str],
    penalty: str,
    iterations: int,
    doublings: int = MAX_DOUBLINGS,
    **extra,
) -> dict:
    """The lowest objective of `variants`, each doubled until doubling gains < 1e-5 (at most
    `doublings` times; `converged` says whether it got there)."""
    lowest, record = float("inf"), {}
    for variant in variants:
        count, previous, converged = iterations, None, False
        for doubling in range(doublings + 1):
            count = iterations * 2**doubling
            result, _ = solve(built, variant, penalty, count, **extra)
            value = min(result.history["objective"])
            if previous is not None and (previous - value) <= DOUBLING_RTOL * value:
                converged = True
                break
            previous = value
        record[variant] = {"iterations": count, "objective": value, "converged": converged}
        lowest = min(lowest, value)
    return {"objective": lowest, "runs": record}


def time_to(built, variant: str, penalty: str, level: float, budget: int, pair: float, **extra):
    """Iterations, seconds and pairs to `level`, or how far the budget got: pairs of the
    median pair timed during the run (`pair` when it was too short to time one), and of `pair`
    (the one before every variant)."""
    during: list[float] = []
    result, stamps = solve(built, variant, penalty, budget, level=level, pairs=during, **extra)
    pair_during = float(np.median(during)) if during else pair
    objective = np.array(result.history["objective"])
    reached = np.nonzero(objective <= level)[0]
    if not reached.size:
        return {
            "reached": False,
            "iterations_run": budget,
            "best_relative_excess": float(objective.min() / level * (1 + TARGET) - 1),
            "pairs_run": stamps[-1] / pair_during,
            "pair_s_during": pair_during,
        }, result
    iterations = int(reached[0]) + 1
    seconds = stamps[iterations - 1]
    return {
        "reached": True,
        "iterations": iterations,
        "seconds": seconds,
        "setup_s": result.setup_s,
        "pairs": seconds / pair_during,
        "pair_s_during": pair_during,
        "pairs_of_pair_before": seconds / pair,
    }, result


def balls(volume, scene, centres) -> bool:
    reports = locate_points(volume, scene, centres)
    return all(r.within(lateral_voxels=1, axial_voxels=2) for r in reports)


def warm_starts(built, args, pair: float) -> dict[str, object]:
    """Each λ of `SWEEP_LAMBDAS` to 1e-3 of its own minimum, cold and from the previous one."""
    figures: dict[str, object] = {}
    previous = None
    for lam in SWEEP_LAMBDAS:
        if args.warm_start_iterations:
            level = minimum(built, ["sparsa"], "l1", args.warm_start_iterations, 0, lambda_rel=lam)
        else:
            level = minimum(built, ["sparsa"], "l1", args.reference_iterations, lambda_rel=lam)
        figures[f"lambda_{lam:g}_minimum"] = level
        target = level["objective"] * (1 + TARGET)
        cold_run, _ = time_to(built, "sparsa", "l1", target, args.budget, pair, lambda_rel=lam)
        warm_run, result = time_to(
            built, "sparsa", "l1", target, args.budget, pair, lambda_rel=lam, initial=previous
        )
        figures[f"lambda_{lam:g}"] = {"cold": cold_run, "warm": warm_run}
        previous = result.volume
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-iterations", type=int, default=400)
    parser.add_argument("--budget", type=int, default=1500)
    parser.add_argument(
        "--l1-minimum", type=float, help="the L1 minimum of an earlier run, instead of its runs"
    )
    parser.add_argument("--variants", default="sparsa,sparsa-rank16,fista,fista-rank16,admm")
    parser.add_argument("--tv-variants", default="admm-tv,tv")
    parser.add_argument("--tv-budget", type=int, default=1000)
    parser.add_argument("--tv-reference-iterations", type=int, default=800)
    phases = parser.add_mutually_exclusive_group()
    phases.add_argument("--no-warm-starts", action="store_true")
    phases.add_argument("--only-warm-starts", action="store_true", help="skip the L1 and TV runs")
    parser.add_argument(
        "--warm-start-iterations",
        type=int,
        default=0,
        help="each λ's minimum from one SpaRSA run this long (default: the doubling rule)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        os.environ["ZCAM_CACHE_DIR"] = cache
        os.environ["ZCAM_CACHE_MAX_MB"] = "0"
        figures = measure(args)
    print_figures(figures, args.json)
    return 0


def measure(args: argparse.Namespace) -> dict[str, object]:
    built, centres = problem()
    op = built.operator
    figures: dict[str, object] = {
        "cores": os.cpu_count(),
        "load_1min_before": os.getloadavg()[0],
        "scene_shape": list(built.scene.shape),
        "fft_shape": list(op.fft_shape),
    }
    pair_before = pair_s(op)
    timings: dict[str, object] = {}
    if not args.only_warm_starts:
        figures.update(variants(built, centres, args, pair_before, timings))
    if not args.no_warm_starts:
        figures["warm_starts"] = warm_starts(built, args, pair_before)
    figures["pair_s"] = {"before": pair_before, "after": pair_s(op)}
    figures["time_to_1e-3_of_minimum"] = timings
    figures["load_1min_after"] = os.getloadavg()[0]
    return figures


def variants(built, centres, args, pair_before: float, timings: dict) -> dict[str, object]:
    """The L1 and TV minima and each variant's time to them (into `timings`)."""
    figures: dict[str, object] = {}
    if args.l1_minimum:
        l1 = {"objective": args.l1_minimum, "runs": "given (--l1-minimum)"}
    else:
        l1 = minimum(built, ["sparsa"], "l1", args.reference_iterations)
    figures["l1_minimum"] = l1
    level = l1["objective"] * (1 + TARGET)
    for variant in args.variants.split(","):
        timings[variant], result = time_to(built, variant, "l1", level, args.budget, pair_before)
        if variant == "sparsa" and timings[variant]["reached"]:
            figures["balls_at_1e-3_sparsa"] = balls(result.volume, built.scene, centres)
    if args.tv_variants:
        tv = minimum(built, args.tv_variants.split(",")[:1], "tv", args.tv_reference_iterations, 1)
        figures["tv_minimum"] = tv
        tv_level = tv["objective"] * (1 + TARGET)
        for variant in args.tv_variants.split(","):
            timings[variant], _ = time_to(
                built, variant, "tv", tv_level, args.tv_budget, pair_before
            )
    return figures


if __name__ == "__main__":
    sys.exit(main())
