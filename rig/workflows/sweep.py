"""Many reconstructions at once (`reconstruct_many`, `zcam reconstruct RUN [RUN …] --out DIR`).

A sweep is every (run, setting) pair, a setting being a solver, a λ_rel and a model; each pair
is one task, written to DIR/<run>/<setting>/ (a volume folder, `rig.storage.volumes`) with
<setting> = `<solver>-lambda<λ>-<model>`. DIR/sweep.json indexes them: the calibration, the
settings and, per task, its folder, status (done, kept, failed), iterations, stop reason, final
objective and times. It is rewritten (atomically) after every finished task. Once every task
has finished, DIR/comparison.png shows every volume's projections on one intensity scale
(`rig.storage.volume_figures.write_comparison`).

Where the tasks run:
- on dask.distributed (the optional extra, pip install 'zcam[dask]'): by default a
  `LocalCluster` of worker processes sized to the machine, one thread each, with the FFT
  threads of a task set to cores // workers so that the transforms never oversubscribe the
  cores, and glibc's allocator left as it is (`local_cluster`); or, with
  `scheduler="tcp://host:8786"`, an existing cluster, where each task uses one FFT thread per
  worker thread (its workers should run with `local_cluster`'s settings: the README's dask
  configuration and `--preload zcam.rig.workflows.sweep`).
  The client sends each worker only the task's description (paths and options): the worker
  opens the run and reads its frames from the run's Zarr itself, and returns the small
  summary; the volume goes straight to DIR. A worker keeps its operators
  (`recon.reconstruct.OperatorCache`, one per worker thread), so the kernel, its spectrum and
  the operator's eigenpairs are built once per geometry, not once per task.
- without dask, in this process, one task after another (with a warning that says so).

The local cluster is reachable by this user only (DESIGN.md §6a, the threat model): its
scheduler, nannies and workers listen on 127.0.0.1 over TLS with mutual authentication, with a
certificate and key made for this sweep and held in memory (`distributed.security.Security
.temporary()`, which needs `cryptography`, part of the `dask` extra), so another local user's
client cannot connect, let alone run code; its dashboard is off.

Lost workers end a sweep in bounded time: a task whose worker dies is retried up to
`TASK_RETRIES` times and then fails with a line naming it; a sweep left with no worker for
`NO_WORKER_S` (their nannies could not restart them) fails every task not yet finished; a local
cluster whose workers die while it starts is started again, up to `CLUSTER_START_TRIES` times.
The finished volumes are kept, so `--resume` completes the sweep.

A finished volume is never recomputed: a task whose folder already holds a complete volume
(volume folders appear by an atomic rename) returns its summary, so `resume=True` continues a
sweep in an existing DIR, and a task rescheduled after its worker died once it had written its
volume costs nothing.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from zcam.calib.record import Calibration
from zcam.config.errors import InputError
from zcam.config.files import write_json_atomic
from zcam.config.recon import ReconOptions
from zcam.recon.operator import usable_cores
from zcam.recon.reconstruct import OperatorCache
from zcam.rig.errors import RigError
from zcam.rig.storage.volume_figures import max_projections, write_comparison
from zcam.rig.storage.volumes import open_volume
from zcam.rig.workflows.calibrate import RunSource, as_run
from zcam.rig.workflows.reconstruct import (
    ReconstructionSetup,
    as_calibration,
    available_memory_bytes,
    execute,
    known_solver,
    prepare,
)

log = logging.getLogger(__name__)

SWEEP_SCHEMA_VERSION = 1
INDEX_NAME = "sweep.json"
SETTING_KEYS = ("solver", "lambda_rel", "model")
SUMMARY_NAME = "summary.json"
COMPARISON_NAME = "comparison.png"


@dataclass(frozen=True)
class TaskResult:
    """One finished (run, setting): its folder and its summary (`open_volume(out)` reads it);
    `task_s` the task's time where it ran, from reading the run to the written volume (0 for a
    volume kept from before)."""

    run: str
    setting: str
    out: Path
    status: str
    summary: dict[str, Any]
    task_s: float = 0.0


@dataclass
class SweepOutcome:
    """What `reconstruct_many` did: every task's result, and the index written to sweep.json."""

    results: list[TaskResult]
    index: dict[str, Any]


def setting_name(solver: str, lambda_rel: float | str, model: str) -> str:
    """The folder name of a setting: `fista-lambda0.003-sensor` (`-lambdaauto-` for auto)."""
    value = lambda_rel if isinstance(lambda_rel, str) else f"{lambda_rel:g}"
    return f"{solver}-lambda{value}-{model}"


def _dask() -> Any | None:
    """dask.distributed, or None when it (or `cryptography`, which its TLS needs) is missing."""
    try:
        import cryptography  # noqa: F401
        import distributed
    except ImportError:
        return None
    return distributed


_local = threading.local()


def _worker_cache() -> OperatorCache:
    """This thread's operators (a worker process keeps them between tasks)."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = OperatorCache()
    return cache


def run_task(spec: dict[str, Any]) -> dict[str, Any]:
    """One task, where it runs: prepare, reconstruct with the thread's operator cache, write
    the volume; a folder that already holds a volume is returned as it is."""
    start = time.perf_counter()
    out = Path(spec["out"])
    if (out / SUMMARY_NAME).is_file():
        summary = json.loads((out / SUMMARY_NAME).read_text(encoding="utf-8"))
        return {"status": "kept", "summary": summary, "out": str(out), "task_s": 0.0}
    setup = prepare(spec["run"], spec["calibration"], spec["options"])
    cache = _worker_cache()
    builds = cache.builds
    result = execute(setup, progress=False, cache=cache, workers=spec["fft_workers"])
    result.summary["operator_reused"] = cache.builds == builds
    out.parent.mkdir(parents=True, exist_ok=True)
    result.write(out)
    elapsed = time.perf_counter() - start
    return {"status": "done", "summary": result.summary, "out": str(out), "task_s": elapsed}


def _task_entry(run: str, name: str, outcome: dict[str, Any]) -> dict[str, Any]:
    summary = outcome.get("summary") or {}
    history = summary.get("history", {}).get("objective") or [math.nan]
    timings = summary.get("timings_s", {})
    entry = {
        "run": run,
        "setting": name,
        "out": outcome["out"],
        "status": outcome["status"],
        "iterations": summary.get("iterations"),
        "stop_reason": summary.get("stop_reason"),
        "final_objective": history[-1],
        "solver_s": timings.get("solver_s"),
        "total_s": timings.get("total_s"),
        "task_s": outcome.get("task_s"),
        "operator_reused": summary.get("operator_reused"),
    }
    if "error" in outcome:
        entry["error"] = outcome["error"]
    return entry


def _local_cluster_size(n_tasks: int, peak_bytes: int) -> tuple[int, int]:
    """(workers, FFT threads per task): no more workers than cores, tasks, or memory allows."""
    cores = usable_cores()
    by_memory = max(1, int(0.8 * available_memory_bytes() // max(peak_bytes, 1)))
    workers = max(1, min(cores, n_tasks, by_memory))
    return workers, max(1, cores // workers)


def reconstruct_many(
    runs: Sequence[RunSource],
    calibration: Calibration | str | Path,
    out: str | Path,
    *,
    settings: Sequence[dict[str, Any]] | None = None,
    scheduler: str | Any | None = None,
    n_workers: int | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[TaskResult], Any] | None = None,
    use_dask: bool = True,
    **options: Any,
) -> SweepOutcome:
    """Reconstruct every run with every setting; volumes in OUT/<run>/<setting>/.

    Parameters
    ----------
    runs
        Scene runs (`Run`s or folders) sharing `calibration`; their folder names must differ.
    calibration
        A `Calibration` or its file.
    out
        The sweep's folder; it must not exist unless `resume`.
    settings
        Dicts of ``solver``, ``lambda_rel`` and ``model`` (any left out, or None, take the
        `reconstruct` default). Default: one setting of defaults.
    scheduler
        A dask scheduler address (``tcp://host:8786``) or cluster object (its security is
        used); default: a `LocalCluster` sized to the machine (`n_workers` processes of one
        thread, FFT threads cores // workers; `local_cluster`).
    resume
        Continue in an existing `out`, keeping every volume already finished there.
    callback
        Called with each `TaskResult` as it finishes (in the calling process).
    use_dask
        False runs the tasks in this process one after another.
    options
        The other keywords of `reconstruct` (iterations, tol, kernel, planes, depth_range_mm,
        binning, roi_px, scene_margin), the same for every task; each task's are checked
        into one `config.recon.ReconOptions` before any work.

    Returns
    -------
    SweepOutcome
        `.results` (one `TaskResult` per task, in sweep order) and `.index` (sweep.json).
    """
    common = ReconOptions.from_keywords(**options)
    return run_sweep(
        runs,
        calibration,
        out,
        sweep_options(common, settings or [{}]),
        scheduler=scheduler,
        n_workers=n_workers,
        resume=resume,
        progress=progress,
        callback=callback,
        use_dask=use_dask,
    )


def sweep_options(common: ReconOptions, settings: Sequence[dict[str, Any]]) -> list[ReconOptions]:
    """One task's options per setting (a dict of `SETTING_KEYS`, None not given) over `common`,
    each checked (InputError naming the option; a solver against recon's registry)."""
    choices = []
    for setting in settings:
        unknown = set(setting) - set(SETTING_KEYS)
        if unknown:
            raise InputError(f"settings: unknown keys {sorted(unknown)}; expected {SETTING_KEYS}")
        choices.append(known_solver(common.updated(**setting)))
    return choices


def run_sweep(
    runs: Sequence[RunSource],
    calibration: Calibration | str | Path,
    out: str | Path,
    choices: Sequence[ReconOptions],
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[TaskResult], Any] | None = None,
    use_dask: bool = True,
) -> SweepOutcome:
    """`reconstruct_many` with each setting's options checked already (`sweep_options`: they
    differ in `SETTING_KEYS` alone)."""
    out = Path(out)
    if out.exists() and not resume:
        raise InputError(f"{out}: already exists; choose another folder, or resume")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: expected a folder for the sweep")
    opened = [as_run(run) for run in runs]
    names = [run.path.name for run in opened]
    if len(set(names)) != len(names):
        raise InputError(f"runs: folder names must differ (they name OUT/<run>/), got {names}")
    calibration_object, calibration_path = as_calibration(calibration)
    calibration_spec: Calibration | str = (
        str(calibration_path.resolve()) if calibration_path is not None else calibration_object
    )
    tasks: list[tuple[str, str, ReconOptions, ReconstructionSetup]] = []
    for run, name in zip(opened, names, strict=True):
        for chosen in choices:
            setup = prepare(run, calibration_object, chosen)
            label = setting_name(setup.options.solver, setup.lambda_rel, setup.options.model)
            tasks.append((name, label, chosen, setup))
    labels = [(name, label) for name, label, _, _ in tasks]
    if len(set(labels)) != len(labels):
        raise InputError("settings: two settings name the same folder (repeated values?)")
    out.mkdir(parents=True, exist_ok=True)
    peak = max(setup.estimate.peak_bytes for *_, setup in tasks)
    distributed = _dask() if use_dask else None
    if use_dask and distributed is None:
        warnings.warn(
            "dask.distributed is not installed (or cryptography, which its TLS needs, is not), "
            "so the sweep runs its tasks one after another in this process (pip install "
            "'zcam[dask]' for a parallel sweep)",
            stacklevel=2,
        )
    index: dict[str, Any] = {
        "schema_version": SWEEP_SCHEMA_VERSION,
        "calibration": str(calibration_path) if calibration_path else None,
        "runs": [str(run.path) for run in opened],
        "settings": [
            {k: v for k, v in choice.given().items() if k in SETTING_KEYS} for choice in choices
        ],
        "options": {k: v for k, v in choices[0].given().items() if k not in SETTING_KEYS},
        "estimate_peak_bytes": peak,
        "tasks": [],
    }
    specs = [
        {
            "run": str(setup.run.path.resolve()),
            "calibration": calibration_spec,
            "options": task_options,
            "out": str((out / name / label).resolve()),
        }
        for name, label, task_options, setup in tasks
    ]
    start = time.perf_counter()
    if distributed is None:
        outcomes = _run_sequential(specs, labels, index, out, progress, callback)
    else:
        outcomes = _run_distributed(
            distributed, specs, labels, index, out, scheduler, n_workers, peak, progress, callback
        )
    index["elapsed_s"] = time.perf_counter() - start
    index["tasks"] = [_task_entry(*labels[k], outcomes[k]) for k in range(len(specs))]
    failures = [k for k, o in enumerate(outcomes) if o["status"] == "failed"]
    if not failures:
        _write_comparison(out / COMPARISON_NAME, labels, outcomes)
        index["comparison"] = COMPARISON_NAME
    write_json_atomic(out / INDEX_NAME, index)
    index = json.loads((out / INDEX_NAME).read_text(encoding="utf-8"))
    if failures:
        first = outcomes[failures[0]]
        raise first["exception"]
    results = [
        TaskResult(*labels[k], Path(o["out"]), o["status"], o["summary"], o["task_s"])
        for k, o in enumerate(outcomes)
    ]
    return SweepOutcome(results, index)


def _write_comparison(
    path: Path, labels: list[tuple[str, str]], outcomes: list[dict[str, Any]]
) -> None:
    """Every volume's projections on one scale, reading one volume at a time."""
    rows = []
    for (run, setting), outcome in zip(labels, outcomes, strict=True):
        volume = open_volume(outcome["out"])
        title = f"{run} / {setting}"
        rows.append((title, max_projections(volume.volume), volume.axes_mm, volume.truth_mm))
    write_comparison(path, rows)


def _record(
    k: int,
    outcome: dict[str, Any],
    labels: list[tuple[str, str]],
    index: dict[str, Any],
    out: Path,
    done: dict[int, dict[str, Any]],
    callback: Callable[[TaskResult], Any] | None,
) -> None:
    done[k] = outcome
    index["tasks"] = [_task_entry(*labels[j], done[j]) for j in sorted(done)]
    write_json_atomic(out / INDEX_NAME, index)
    status = outcome["status"]
    if status == "failed":
        log.warning("%s/%s: failed: %s", *labels[k], outcome["error"])
    else:
        log.info("%s/%s: %s", *labels[k], status)
    if callback is not None and status != "failed":
        callback(
            TaskResult(
                *labels[k], Path(outcome["out"]), status, outcome["summary"], outcome["task_s"]
            )
        )


def _failed(spec: dict[str, Any], error: BaseException) -> dict[str, Any]:
    return {"status": "failed", "out": spec["out"], "error": str(error), "exception": error}


def _run_sequential(
    specs: list[dict[str, Any]],
    labels: list[tuple[str, str]],
    index: dict[str, Any],
    out: Path,
    progress: bool,
    callback: Callable[[TaskResult], Any] | None,
) -> list[dict[str, Any]]:
    index["scheduler"] = "sequential"
    done: dict[int, dict[str, Any]] = {}
    for k in tqdm(range(len(specs)), desc="sweep", unit="task", disable=not progress):
        spec = {**specs[k], "fft_workers": None}
        try:
            outcome = run_task(spec)
        except Exception as error:
            outcome = _failed(spec, error)
        _record(k, outcome, labels, index, out, done, callback)
    return [done[k] for k in range(len(specs))]


QUIET_CLUSTER = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "500ms",
}
"""The dask settings of `local_cluster`: a sweep's tasks are long and busy every core, and
distributed's defaults (a sampling profiler in every worker every 10 ms, event-loop ticks every
20 ms, memory checks every 100 ms, system monitors every 500 ms) took about a tenth of a core
per worker and as much again in the scheduler's process (measured on 2 idle workers: 1.9 s of
CPU in 20 s; 0.4 s with these)."""

PRELOAD = "zcam.rig.workflows.sweep"
"""The module a worker imports as it starts (`dask_setup`), so that a worker's first task does
not pay for zcam's, scipy's, zarr's and matplotlib's imports."""


def dask_setup(worker: Any) -> None:
    """Run by dask as a worker preloads this module: import what a task's writing needs
    (matplotlib's figure and Agg canvas are imported only when a figure is drawn)."""
    import matplotlib.backends.backend_agg
    import matplotlib.figure  # noqa: F401


TASK_RETRIES = 3
"""How many times a task is started again after its worker died running it (dask's
`allowed-failures`); one more death fails it (`KilledWorker`)."""
NO_WORKER_S = 60.0
"""How long a sweep waits with no worker at all (killed, and their nannies could not restart
them) before it fails the tasks not yet finished."""
CLUSTER_START_TRIES = 3
"""How many times a local cluster whose workers die while it starts is started afresh."""
_POLL_S = 1.0
"""How often a sweep with nothing finishing looks for its workers (a finished task is taken at
once)."""


def local_cluster(distributed: Any, workers: int) -> Any:
    """A `LocalCluster` of `workers` processes with one thread each, on 127.0.0.1 over TLS
    with a certificate of its own (see the module docstring), no dashboard, `QUIET_CLUSTER`'s
    settings and `TASK_RETRIES`, each worker importing zcam as it starts (`PRELOAD`). Its
    workers start with distributed's BLAS and OpenMP thread limits but glibc's own allocator
    settings: distributed also sets MALLOC_TRIM_THRESHOLD_=65536, and setting it fixes glibc's
    mmap threshold at 128 kB, so every FFT temporary above that (a plane's transform) is
    mapped, faulted in and unmapped again; at the paper's size that made each FISTA iteration
    37 % slower. A start whose workers die is tried again (`CLUSTER_START_TRIES`), then
    refused with a RigError."""
    import dask
    from distributed.security import Security

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}))
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    config = {
        **QUIET_CLUSTER,
        "distributed.nanny.pre-spawn-environ": environ,
        "distributed.scheduler.allowed-failures": TASK_RETRIES,
    }
    attempt = 1
    while True:
        try:
            with dask.config.set(config):
                return distributed.LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    protocol="tls://",
                    security=Security.temporary(),
                    dashboard_address=None,
                    preload=[PRELOAD],
                )
        except (RuntimeError, OSError) as error:
            if attempt == CLUSTER_START_TRIES:
                raise RigError(
                    "dask LocalCluster",
                    "start",
                    detail=f"its workers died while it started, {CLUSTER_START_TRIES} times "
                    f"({error}); run the sweep again (--resume keeps its finished volumes)",
                ) from None
            log.warning("the local dask cluster failed to start (%s); starting it again", error)
            attempt += 1


def _lost_task(label: tuple[str, str], why: str) -> RigError:
    return RigError(
        f"sweep task {label[0]}/{label[1]}",
        "reconstruct",
        detail=f"{why}; --resume completes it",
    )


def _outcome(
    distributed: Any, future: Any, spec: dict[str, Any], label: tuple[str, str]
) -> dict[str, Any] | None:
    """A finished future's outcome, its failure (a task whose workers kept dying named), or
    None when its result was lost with its worker before it could be fetched (the scheduler
    runs the task again, which finds its volume written: "kept")."""
    try:
        outcome: dict[str, Any] = future.result(timeout=_POLL_S)
        return outcome
    except TimeoutError:
        return None
    except distributed.KilledWorker:
        why = f"its worker died {TASK_RETRIES + 1} times while running it"
        return _failed(spec, _lost_task(label, why))
    except Exception as error:
        return _failed(spec, error)


def _run_distributed(
    distributed: Any,
    specs: list[dict[str, Any]],
    labels: list[tuple[str, str]],
    index: dict[str, Any],
    out: Path,
    scheduler: str | Any | None,
    n_workers: int | None,
    peak_bytes: int,
    progress: bool,
    callback: Callable[[TaskResult], Any] | None,
) -> list[dict[str, Any]]:
    cluster = None
    if scheduler is None:
        workers, fft_workers = _local_cluster_size(len(specs), peak_bytes)
        if n_workers is not None:
            workers, fft_workers = n_workers, max(1, usable_cores() // n_workers)
        cluster = local_cluster(distributed, workers)
        client = distributed.Client(cluster)
        index["scheduler"] = f"LocalCluster({workers} workers, 1 thread, {fft_workers} FFT)"
    else:
        fft_workers = 1
        try:
            client = distributed.Client(scheduler, timeout="10s")
        except OSError as error:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({error})") from None
        index["scheduler"] = str(getattr(scheduler, "scheduler_address", scheduler))
        log.info("dask dashboard: %s", client.dashboard_link)
    done: dict[int, dict[str, Any]] = {}
    record_to = (labels, index, out, done, callback)
    try:
        futures = {
            client.submit(
                run_task,
                {**spec, "fft_workers": fft_workers},
                key=f"zcam-{labels[k][0]}-{labels[k][1]}-{os.getpid()}-{k}",
                pure=False,
            ): k
            for k, spec in enumerate(specs)
        }
        pending = set(futures)
        no_worker_since: float | None = None
        with tqdm(total=len(specs), desc="sweep", unit="task", disable=not progress) as bar:
            while pending:
                try:
                    finished, pending = distributed.wait(
                        pending, timeout=_POLL_S, return_when="FIRST_COMPLETED"
                    )
                except TimeoutError:
                    finished = set()
                for future in finished:
                    k = futures[future]
                    outcome = _outcome(distributed, future, specs[k], labels[k])
                    if outcome is None:
                        pending.add(future)
                        continue
                    _record(k, outcome, *record_to)
                    bar.update(1)
                if not pending or client.nthreads():
                    no_worker_since = None
                    continue
                no_worker_since = no_worker_since or time.monotonic()
                if time.monotonic() - no_worker_since > NO_WORKER_S:
                    client.cancel(list(pending))
                    why = f"the sweep had no dask worker for {NO_WORKER_S:g} s"
                    for future in pending:
                        k = futures[future]
                        _record(k, _failed(specs[k], _lost_task(labels[k], why)), *record_to)
                        bar.update(1)
                    break
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [done[k] for k in range(len(specs))]
