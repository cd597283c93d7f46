"""Sweeps: 8 reconstructions at the paper's size, sequential against a dask LocalCluster of 2
workers with 1 thread each (issue 14, part 3). Prints figures; gates nothing.

    .venv/bin/python benchmarks/sweep.py [--iterations 50] [--json]

The independent fixture's mseq-2-8 stack is imported twice (two noise seeds) as runs of
64 × 114 × 171 with an ideal calibration; the sweep is those 2 runs × 4 values of λ_rel
(FISTA, sensor model, no scene margin: a 64 × 114 × 171 scene), through `reconstruct_many`:
once in a child process pinned to one core (the serial time the ideal is measured against),
once in this process (each task using every core for its FFTs: what a sweep without dask
gets), and once on a fresh LocalCluster(2 workers, 1 thread, 1 FFT thread each; the one
`reconstruct_many` starts, `rig.workflows.sweep.local_cluster`). Figures: the
wall times, the speed-up over each sequential run, the ideal for the cores used
(min(cores, workers) over one core), the efficiency (one-core time / (workers × cluster time)),
the sum of the tasks' own times on the cluster, and the per-task overhead:
(wall × workers − Σ task time) / tasks, the
time a worker spends on a task outside `execute` (scheduling, transfer, start-up), spread over
the tasks (a task's time is `TaskResult.task_s`, from opening the run to the written volume).
The cluster's start-up (with its workers' imports, `PRELOAD`) is timed separately and not
counted in its wall time, as the one-core child's imports are not counted in its.
Each phase starts with an empty kernel cache of its own (`fresh_cache`): without that, the
first phase paid for the kernels and the eigenpairs of every later one. The machine's own
ceiling, without dask: each run's 4 tasks in its own one-core child, both
children at once on different cores (`pinned_pair_s`, the slower child's wall time), its
efficiency (one-core time / (2 × pinned pair)), and the cluster's time over it (what dask adds
beyond two cores sharing memory and cache).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from printing import print_figures

from zcam.rig.cli import main as zcam
from zcam.rig.workflows.sweep import local_cluster, reconstruct_many

FIXTURE = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "fig5"
LAMBDAS = (0.001, 0.002, 0.003, 0.006)


def quiet_zcam(argv: list[str]) -> None:
    """Run a zcam command in this process, its report kept off this script's stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        status = zcam(argv)
    assert status == 0, argv


def make_runs(folder: Path) -> tuple[list[Path], Path]:
    base = Path(os.environ["ZCAM_FIXTURES"]) / "fig5" if "ZCAM_FIXTURES" in os.environ else FIXTURE
    fixture = dict(np.load(base / "mseq-2-8.npz"))
    np.save(folder / "cells.npy", fixture["mask_cells"])
    runs = []
    for seed in (0, 1):
        noise = np.random.default_rng(seed).normal(
            0.0, float(fixture["noise_sigma"]), fixture["frames"].shape
        )
        np.savez(
            folder / f"noisy{seed}.npz",
            frames=(fixture["frames"] + noise).astype(np.float32),
            gaps_mm=fixture["gaps_mm"],
            pixel_pitch_mm=fixture["pixel_pitch_mm"],
        )
        run = folder / f"run{seed}"
        argv = [
            "-q",
            "import",
            folder / f"noisy{seed}.npz",
            "--out",
            run,
            "--mask-cells",
            folder / "cells.npy",
            "--mask-pitch-mm",
            repr(float(fixture["mask_pitch_mm"])),
        ]
        quiet_zcam([str(a) for a in argv])
        runs.append(run)
    calibration = folder / "calibration.json"
    quiet_zcam(["-q", "calibrate", str(runs[0]), "--ideal", "--out", str(calibration)])
    return runs, calibration


def sweep_options(iterations: int) -> tuple[list[dict[str, object]], dict[str, object]]:
    settings = [{"solver": "fista", "lambda_rel": lam} for lam in LAMBDAS]
    return settings, dict(iterations=iterations, scene_margin=0, progress=False)


def fresh_cache(folder: Path, phase: str) -> None:
    """An empty kernel cache for the next phase (and the processes it starts), so that each
    pays for its own kernels and eigenpairs as a first sweep of a new geometry does."""
    os.environ["ZCAM_CACHE_DIR"] = str(folder / f"cache-{phase}")


def one_core_child(folder: Path, iterations: int, runs: list[str]) -> int:
    """In the pinned child: the sweep of `runs` one task after another; prints its wall time."""
    settings, options = sweep_options(iterations)
    start = time.perf_counter()
    reconstruct_many(
        [folder / run for run in runs],
        folder / "calibration.json",
        folder / f"one-core-{'-'.join(runs)}",
        settings=settings,
        use_dask=False,
        **options,
    )
    print(json.dumps({"seconds": time.perf_counter() - start}))
    return 0


def one_core_children(folder: Path, iterations: int, parts: list[list[str]]) -> list[float]:
    """The sequential sweep of each part of the runs in its own child process, all at once,
    child k pinned to the k-th core of this process (1 FFT thread each); their wall times."""
    cores = sorted(os.sched_getaffinity(0))
    pins = [
        functools.partial(os.sched_setaffinity, 0, {cores[k % len(cores)]})
        for k in range(len(parts))
    ]
    children = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--one-core-child",
                str(folder),
                "--iterations",
                str(iterations),
                "--runs",
                ",".join(runs),
            ],
            preexec_fn=pins[k],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for k, runs in enumerate(parts)
    ]
    outputs = [child.communicate()[0] for child in children]
    assert all(child.returncode == 0 for child in children)
    return [float(json.loads(out.splitlines()[-1])["seconds"]) for out in outputs]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--one-core-child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--runs", default="run0,run1", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one_core_child:
        return one_core_child(args.one_core_child, args.iterations, args.runs.split(","))
    import distributed

    settings, options = sweep_options(args.iterations)
    figures: dict[str, object] = {"cores": os.cpu_count(), "load_1min_before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        runs, calibration = make_runs(folder)
        fresh_cache(folder, "one-core")
        [figures["sequential_one_core_s"]] = one_core_children(
            folder, args.iterations, [["run0", "run1"]]
        )
        fresh_cache(folder, "pinned-pair")
        figures["pinned_pair_s"] = max(
            one_core_children(folder, args.iterations, [["run0"], ["run1"]])
        )
        fresh_cache(folder, "sequential")
        start = time.perf_counter()
        sequential = reconstruct_many(
            runs, calibration, folder / "sequential", settings=settings, use_dask=False, **options
        )
        figures["sequential_s"] = time.perf_counter() - start
        fresh_cache(folder, "dask")
        start = time.perf_counter()
        cluster = local_cluster(distributed, 2)
        figures["cluster_start_s"] = time.perf_counter() - start
        with cluster:
            start = time.perf_counter()
            parallel = reconstruct_many(
                runs,
                calibration,
                folder / "dask",
                settings=settings,
                scheduler=cluster,
                **options,
            )
            figures["dask_s"] = time.perf_counter() - start
        tasks = len(parallel.results)
        workers = 2
        task_s = sum(r.task_s for r in parallel.results)
        ideal = min(os.cpu_count() or 1, workers)
        figures.update(
            tasks=tasks,
            speed_up_over_one_core=figures["sequential_one_core_s"] / figures["dask_s"],
            speed_up_over_sequential=figures["sequential_s"] / figures["dask_s"],
            ideal_speed_up=ideal,
            efficiency=figures["sequential_one_core_s"] / figures["dask_s"] / ideal,
            pinned_pair_efficiency=figures["sequential_one_core_s"] / figures["pinned_pair_s"] / 2,
            dask_over_pinned_pair=figures["dask_s"] / figures["pinned_pair_s"],
            sequential_task_s=[round(r.task_s, 2) for r in sequential.results],
            dask_task_s=[round(r.task_s, 2) for r in parallel.results],
            per_task_overhead_s=(figures["dask_s"] * workers - task_s) / tasks,
            operators_built_sequential=sum(
                not r.summary["operator_reused"] for r in sequential.results
            ),
            operators_built_dask=sum(not r.summary["operator_reused"] for r in parallel.results),
            max_relative_volume_difference=max(
                _difference(a.out, b.out)
                for a, b in zip(sequential.results, parallel.results, strict=True)
            ),
        )
    figures["load_1min_after"] = os.getloadavg()[0]
    print_figures(figures, args.json)
    return 0


def _difference(first: Path, second: Path) -> float:
    from zcam.rig.storage.volumes import open_volume

    a, b = open_volume(first).model_volume, open_volume(second).model_volume
    return float(np.linalg.norm(a - b) / np.linalg.norm(a))


if __name__ == "__main__":
    sys.exit(main())
