"""Sweeps (`reconstruct_many`, `zcam reconstruct RUN RUN --lambda-rel a,b,c`): layout, resume,
dask.distributed against the sequential run, and a worker killed mid-sweep.

Two small runs (three points each, rendered by the simulator through an mseq-2-5 mask onto a
48 × 64 sensor at 12 gaps, imported with an ideal calibration) are reconstructed with several
λ. References: the single-run `reconstruct` of each (run, λ), and the sequential sweep. The
dask tests start a real `LocalCluster` of two worker processes (one thread each) and kill one
of its worker processes with SIGKILL while tasks are running.
"""

from __future__ import annotations

import json
import os
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest

from zcam.config.errors import InputError
from zcam.recon.grids import inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.recon.registry import solver_choices
from zcam.rig.cli import main as zcam
from zcam.rig.storage.volumes import open_volume
from zcam.rig.workflows import sweep
from zcam.rig.workflows.reconstruct import reconstruct
from zcam.rig.workflows.sweep import reconstruct_many
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene

PITCH_MM = 0.05
SCENES_MM = {
    "run-a": np.array([[0.2, -0.1, 12.0], [-0.3, 0.2, 16.0], [0.1, 0.3, 20.0]]),
    "run-b": np.array([[-0.2, 0.1, 14.0], [0.3, -0.2, 18.0], [0.0, 0.0, 22.0]]),
}
LAMBDAS = (0.001, 0.003, 0.01)
OPTIONS = dict(iterations=25, depth_range_mm=(10.0, 25.0), scene_margin=0, model="resampled")


def write_runs(tmp: Path) -> Path:
    """The two imported runs of `SCENES_MM` and their ideal calibration cal.json in `tmp`
    (tests/test_sweep_stress.py sweeps them too)."""
    gaps = inverse_gaps_mm(5.0, 10.0, 12)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((48, 64), PITCH_MM))
    for name, points in SCENES_MM.items():
        frames = np.stack([renderer.render(Scene(points, np.ones(3)), g) for g in gaps])
        np.savez(
            tmp / f"{name}.npz",
            frames=frames.astype(np.float32),
            gaps_mm=gaps,
            pixel_pitch_mm=PITCH_MM,
        )
        argv = ["import", tmp / f"{name}.npz", "--out", tmp / name, "--mask", "mseq-2-5"]
        assert zcam(["-q", *map(str, argv), "--mask-pitch-mm", "0.08"]) == 0
    argv = ["-q", "calibrate", str(tmp / "run-a"), "--ideal", "--out", str(tmp / "cal.json")]
    assert zcam(argv) == 0
    return tmp


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return write_runs(tmp_path_factory.mktemp("sweep"))


def settings(lambdas=LAMBDAS):
    return [{"solver": "fista", "lambda_rel": lam} for lam in lambdas]


def volumes(outcome) -> dict[tuple[str, str], np.ndarray]:
    return {(r.run, r.setting): open_volume(r.out).model_volume for r in outcome.results}


def relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def sequential(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("sequential") / "sweep"
    outcome = reconstruct_many(
        [runs / "run-a", runs / "run-b"],
        runs / "cal.json",
        out,
        settings=settings(),
        use_dask=False,
        progress=False,
        **OPTIONS,
    )
    return out, outcome


@pytest.mark.slow
def test_the_comparison_puts_every_volume_of_the_sweep_on_one_scale(sequential, keep_figure):
    from zcam.rig.storage.volume_figures import comparison_figure, max_projections

    out, outcome = sequential
    assert outcome.index["comparison"] == "comparison.png"
    image = keep_figure(out / "comparison.png", "sweep-comparison.png")
    assert image.shape[0] > image.shape[1]  # six rows of three panels: taller than wide
    opened = [open_volume(r.out) for r in outcome.results[:2]]
    brighter = 2 * opened[1].volume
    rows = [
        ("first", max_projections(opened[0].volume), opened[0].axes_mm),
        ("doubled", max_projections(brighter), opened[1].axes_mm),
    ]
    panels = comparison_figure(rows).axes[:6]
    assert [panel.images[0].get_clim() for panel in panels] == [(0.0, float(brighter.max()))] * 6


@pytest.mark.slow
def test_sequential_sweep_writes_each_volume_and_the_index(runs, sequential):
    out, outcome = sequential
    index = json.loads((out / "sweep.json").read_text())
    assert index == outcome.index and index["scheduler"] == "sequential"
    names = {(t["run"], t["setting"]) for t in index["tasks"]}
    assert names == {(r, f"fista-lambda{lam:g}-resampled") for r in SCENES_MM for lam in LAMBDAS}
    for task in index["tasks"]:
        assert task["status"] == "done" and task["iterations"] == 25
        assert (out / task["run"] / task["setting"] / "volume.zarr").is_dir()
    # The operators are built once per geometry: every task after the first reuses them.
    assert [t["operator_reused"] for t in index["tasks"]] == [False] + [True] * 5
    # Each volume is the single-run reconstruction of that (run, λ).
    for (run, setting), volume in volumes(outcome).items():
        lam = float(setting.split("lambda")[1].split("-")[0])
        single = reconstruct(
            runs / run,
            runs / "cal.json",
            solver="fista",
            lambda_rel=lam,
            progress=False,
            **OPTIONS,
        )
        assert relative(volume, single.model_volume) <= 1e-6, (run, setting)


@pytest.mark.slow
def test_resume_keeps_finished_volumes_and_computes_only_the_missing(runs, sequential, tmp_path):
    out, _ = sequential
    copy = tmp_path / "sweep"
    import shutil

    shutil.copytree(out, copy)
    shutil.rmtree(copy / "run-b" / "fista-lambda0.003-resampled")
    kept = copy / "run-a" / "fista-lambda0.01-resampled" / "summary.json"
    stamp = kept.stat().st_mtime_ns
    with pytest.raises(Exception, match="already exists"):
        reconstruct_many([runs / "run-a"], runs / "cal.json", copy, use_dask=False, **OPTIONS)
    outcome = reconstruct_many(
        [runs / "run-a", runs / "run-b"],
        runs / "cal.json",
        copy,
        settings=settings(),
        resume=True,
        use_dask=False,
        progress=False,
        **OPTIONS,
    )
    status = {(r.run, r.setting): r.status for r in outcome.results}
    assert status.pop(("run-b", "fista-lambda0.003-resampled")) == "done"
    assert set(status.values()) == {"kept"}
    assert kept.stat().st_mtime_ns == stamp


def test_without_dask_a_sweep_runs_sequentially_and_says_so(runs, tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "_dask", lambda: None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        outcome = reconstruct_many(
            [runs / "run-a"],
            runs / "cal.json",
            tmp_path / "sweep",
            settings=settings((0.003,)),
            progress=False,
            **OPTIONS,
        )
    assert outcome.index["scheduler"] == "sequential"
    assert any("dask.distributed is not installed" in str(w.message) for w in caught)


def test_a_sweep_naming_an_unknown_solver_is_refused_before_any_task(runs, tmp_path):
    """The registry's one line, listing the registered solvers, before the sweep's folder."""
    with pytest.raises(InputError) as refused:
        reconstruct_many(
            [runs / "run-a"],
            runs / "cal.json",
            tmp_path / "sweep",
            settings=[{"solver": "sparsa"}, {"solver": "nosuch"}],
            use_dask=False,
            **OPTIONS,
        )
    assert str(refused.value) == f"solver: expected {solver_choices()}, got 'nosuch'"
    assert "'sparsa'" in str(refused.value) and not (tmp_path / "sweep").exists()


@pytest.mark.slow
def test_sweep_through_the_command_line(runs, tmp_path, capsys):
    argv = [
        "-q",
        "reconstruct",
        runs / "run-a",
        runs / "run-b",
        "--calibration",
        runs / "cal.json",
        "--out",
        tmp_path / "sweep",
        "--lambda-rel",
        "0.001,0.01",
        "--solver",
        "fista,tikhonov",
        "--iters",
        "10",
        "--depth-range-mm",
        "10",
        "25",
        "--scene-margin",
        "0",
        "--scheduler",
        "sequential",
        "--json",
    ]
    assert zcam([str(a) for a in argv]) == 0
    index = json.loads(capsys.readouterr().out)
    assert len(index["tasks"]) == 8
    assert {t["setting"] for t in index["tasks"]} == {
        f"{s}-lambda{lam:g}-sensor" for s in ("fista", "tikhonov") for lam in (0.001, 0.01)
    }
    assert (tmp_path / "sweep" / "sweep.json").is_file()


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with sweep.local_cluster(distributed, 2) as local, distributed.Client(local) as client:
        yield local, client


@pytest.mark.slow
def test_local_cluster_workers_keep_glibcs_allocator_and_one_blas_thread(cluster):
    """distributed's MALLOC_TRIM_THRESHOLD_ is left out (it made every FFT temporary page-fault),
    its thread limits are kept."""
    _, client = cluster
    client.wait_for_workers(2)
    names = ("MALLOC_TRIM_THRESHOLD_", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
    seen = client.run(lambda: [os.environ.get(name) for name in names])
    assert len(seen) == 2
    assert all(values == [None, "1", "1"] for values in seen.values()), seen


@pytest.mark.slow
def test_local_cluster_workers_are_quiet_and_import_zcam_as_they_start(cluster):
    """Each worker runs with `QUIET_CLUSTER`'s settings (no sampling profiler, slower ticks and
    monitors) and has imported the task's modules, matplotlib's figure included, before it
    ran any task (this test runs first on the module's cluster)."""
    import dask

    _, client = cluster
    client.wait_for_workers(2)

    def state(dask_worker):
        import sys

        return {
            "settings": {key: dask.config.get(key) for key in sweep.QUIET_CLUSTER},
            "preloads": [preload.name for preload in dask_worker.preloads],
            "imported": [name in sys.modules for name in (sweep.PRELOAD, "matplotlib.figure")],
        }

    for worker in client.run(state).values():
        assert worker["settings"] == sweep.QUIET_CLUSTER
        assert worker["preloads"] == [sweep.PRELOAD]
        assert worker["imported"] == [True, True]


def test_the_readmes_worker_configuration_is_the_local_clusters():
    """The README's dask configuration for the workers of an existing cluster says what
    `local_cluster` sets: QUIET_CLUSTER, and distributed's MALLOC_TRIM_THRESHOLD_ unset."""
    yaml = pytest.importorskip("yaml")
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    block = readme.split("```yaml\n", 1)[1].split("```", 1)[0]
    settings = yaml.safe_load(block)

    def flat(tree, prefix=""):
        for key, value in tree.items():
            if isinstance(value, dict) and key != "pre-spawn-environ":
                yield from flat(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value

    found = dict(flat(settings))
    assert found.pop("distributed.nanny.pre-spawn-environ") == {"MALLOC_TRIM_THRESHOLD_": None}
    assert found == sweep.QUIET_CLUSTER


@pytest.mark.slow
def test_dask_sweep_equals_the_sequential_one(runs, sequential, cluster, tmp_path):
    local, _ = cluster
    outcome = reconstruct_many(
        [runs / "run-a", runs / "run-b"],
        runs / "cal.json",
        tmp_path / "sweep",
        settings=settings(),
        scheduler=local,
        progress=False,
        **OPTIONS,
    )
    expected = volumes(sequential[1])
    got = volumes(outcome)
    assert got.keys() == expected.keys()
    for key, volume in got.items():
        assert relative(volume, expected[key]) <= 1e-6, key


@pytest.mark.slow
def test_killing_a_worker_mid_sweep_still_completes_it(runs, sequential, cluster, tmp_path):
    local, client = cluster
    client.wait_for_workers(2)
    killed = []

    def kill_a_busy_worker(_result):
        if killed:
            return
        busy = [address for address, keys in client.processing().items() if keys]
        pids = client.run(os.getpid, workers=busy[:1])
        for address, pid in pids.items():
            os.kill(pid, signal.SIGKILL)
            killed.append((address, pid))

    outcome = reconstruct_many(
        [runs / "run-a", runs / "run-b"],
        runs / "cal.json",
        tmp_path / "sweep",
        settings=settings(),
        scheduler=local,
        progress=False,
        callback=kill_a_busy_worker,
        **OPTIONS,
    )
    assert killed, "no worker was busy when the first task finished"
    # A worker killed after writing its volume but before reporting it has its task rescheduled,
    # and the retry finds the volume complete: "kept" (never recomputed), as DESIGN §5 says.
    assert all(r.status in ("done", "kept") for r in outcome.results)
    assert len(outcome.results) == 6 and any(r.status == "done" for r in outcome.results)
    expected = volumes(sequential[1])
    for key, volume in volumes(outcome).items():
        assert relative(volume, expected[key]) <= 1e-6, key
