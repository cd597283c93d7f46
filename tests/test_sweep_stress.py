"""Stress (issue 23, item 4): a sweep whose dask workers are killed again and again ends, with
one clear line per failed task, within a bound of the last kill, and `--resume` then finishes
it with the volumes of a sweep nobody disturbed.

Deselected by default (marker `stress`; .ci/run runs it):

    python -m pytest -m stress tests/test_sweep_stress.py

The sweep is a real `zcam reconstruct RUN RUN --lambda-rel a,b,c` child process on the local
cluster it starts (two worker processes on two cores). The parent kills every worker process of
that cluster (the processes its nannies spawn, found by their multiprocessing command line) with
SIGKILL: first as soon as a worker appears (while the cluster starts), then, once a first
volume is written, at random moments (ZCAM_STRESS_SEED picks another schedule), N_KILLS times
in all or until the sweep ends. The bound is
a hang detector (`rig.workflows.sweep.NO_WORKER_S` plus time for every task on one worker), not
a measure of speed: the sweep either ends or is stuck. Its own lines (`zcam: `) must name each
failed task; distributed's log lines (workers restarting) may come between them.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_sweep import write_runs

from zcam.rig.storage.volumes import open_volume
from zcam.rig.workflows.sweep import NO_WORKER_S, reconstruct_many

pytestmark = [pytest.mark.stress, pytest.mark.slow]

N_KILLS = 12
GAP_S = (1.0, 4.0)
BOUND_S = NO_WORKER_S + 240.0
LAMBDAS = "0.001,0.003,0.01"
ITERATIONS = 1000
"""Long enough that the sweep outlives three kills on a quiet machine too."""
OPTIONS = ["--iters", str(ITERATIONS), "--depth-range-mm", "10", "25", "--scene-margin", "0"]
OPTIONS += ["--model", "resampled"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_runs(tmp_path_factory.mktemp("sweep-stress"))


def _sweep(runs: Path, out: Path, *extra: str) -> subprocess.Popen[str]:
    argv = ["reconstruct", runs / "run-a", runs / "run-b", "--calibration", runs / "cal.json"]
    argv += ["--out", out, "--lambda-rel", LAMBDAS, *OPTIONS, *extra]
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", "-q", *map(str, argv)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _workers(pid: int) -> list[int]:
    """The worker processes of the sweep `pid`: what its nannies spawned."""
    psutil = pytest.importorskip("psutil")
    found = []
    for child in psutil.Process(pid).children(recursive=True):
        try:
            command = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in command or "--multiprocessing-fork" in command:
            found.append(child.pid)
    return found


def _kill_all(pids: list[int]) -> int:
    killed = 0
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
            killed += 1
        except ProcessLookupError:
            pass
    return killed


def _volumes(out: Path) -> dict[str, np.ndarray]:
    return {
        f"{run.name}/{setting.name}": open_volume(setting).model_volume
        for run in sorted(p for p in out.iterdir() if p.is_dir())
        for setting in sorted(run.iterdir())
    }


def test_a_sweep_whose_workers_keep_dying_ends_and_resume_finishes_it(
    runs: Path, tmp_path: Path
) -> None:
    pytest.importorskip("distributed")
    rng = random.Random(int(os.environ.get("ZCAM_STRESS_SEED", "23")))
    out = tmp_path / "sweep"
    child = _sweep(runs, out)
    kills = 0
    try:
        while not _workers(child.pid) and child.poll() is None:
            time.sleep(0.01)
        kills += bool(_kill_all(_workers(child.pid)))  # while the cluster starts
        while not list(out.glob("*/*/summary.json")) and child.poll() is None:
            time.sleep(0.01)  # until the cluster runs tasks: a first volume is written
        while kills < N_KILLS and child.poll() is None:
            if _kill_all(_workers(child.pid)):
                kills += 1
            time.sleep(rng.uniform(*GAP_S))
        try:
            _, err = child.communicate(timeout=BOUND_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the sweep did not end within {BOUND_S:g} s of its last kill ({kills})")
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    print(f"\n{kills} kills; the sweep exited {child.returncode}:\n{err}")  # shown with -s
    assert kills >= 3, f"the sweep ended after {kills} kills; nothing was stressed"
    assert child.returncode in (0, 1), err
    assert "internal error" not in err, err
    ours = [line for line in err.splitlines() if line.startswith("zcam: ")]
    if child.returncode == 1:  # one line per failed task, and the last says what to do
        assert any(": failed: sweep task " in line for line in ours), err
        assert "--resume" in ours[-1], err

    resumed = _sweep(runs, out, "--resume")
    _, err = resumed.communicate(timeout=BOUND_S)
    assert resumed.returncode == 0, err
    assert not list(out.glob("**/.*")), "staging folders of killed workers were left behind"

    clean = tmp_path / "clean"
    reconstruct_many(
        [runs / "run-a", runs / "run-b"],
        runs / "cal.json",
        clean,
        settings=[{"lambda_rel": float(x)} for x in LAMBDAS.split(",")],
        use_dask=False,
        progress=False,
        iterations=ITERATIONS,
        depth_range_mm=(10.0, 25.0),
        scene_margin=0,
        model="resampled",
    )
    expected, got = _volumes(clean), _volumes(out)
    assert got.keys() == expected.keys() and len(got) == 6
    for key, volume in got.items():
        np.testing.assert_array_equal(volume, expected[key], err_msg=key)
