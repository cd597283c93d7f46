"""Stress (issue 12 acceptance): 30 random SIGKILLs across acquire and resume, with the stage
emulator's faults and the virtual camera's at about 2 %; the finished run is bit-identical to a
clean run on the same seed, no committed frame is ever lost or changed, and the true gap never
goes to 0 or below.

Deselected by default (marker `stress`); run it with

    python -m pytest -m stress -s tests/test_stress.py

(`-s` shows the table of fault classes; ZCAM_STRESS_SEED picks another schedule).

Each session is a real child process running the acquisition on the simulated rig: the real
GRBL driver over a pty to the emulator started in that child with `zcam.sim.faults.Faults`
(each fault kind strikes the command, or the move, drawn from a geometric distribution with
p = 0.02, so about 2 % of commands carry one; the Faults API allows one of each per session).
The virtual camera drops or repeats about 2 % of its captures, at least one of each
(`sim.camera_faults`: the same capture numbers in every session, as the profile must not change
on resume). A thread in the
child samples the emulator's true carriage every half millisecond and records the lowest true
gap. The parent kills a session with SIGKILL at a random moment (uniform over a clean
session's duration, so kills land in start-up, homing, motion, frame writes and teardown), then
checks the run folder and starts the next session with --resume, until 30 kills have landed
and a last session completes. The sensor is noiseless (shot and read noise off) so that a frame
is a function of the true stage position only, and can be compared bit for bit.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from zcam.config import toml_text
from zcam.rig.storage.runs import JOURNAL_NAME, RECORD_NAME, open_run, read_journal

N_KILLS = 30
RATE = 0.02
N_POSITIONS = 24
MAX_SESSIONS = 150

CHILD = textwrap.dedent(
    """
    import contextlib, json, math, os, random, sys, threading, time
    from zcam.config.profile import load_profile
    from zcam.rig.devices.opener import Devices
    from zcam.rig.devices.simulated import open_sim_rig
    from zcam.rig.workflows.acquire import run_acquisition
    from zcam.sim.faults import Faults

    profile_path, run_dir, log_path, gap_path, seed, rate = sys.argv[1:7]
    rng, rate = random.Random(int(seed)), float(rate)

    def strike():
        return 1 + int(math.log(1.0 - rng.random()) / math.log(1.0 - rate)) if rate else None

    faults = Faults(
        drop_reply_to=strike(),
        corrupt_reply_to=strike(),
        stall_on_move=strike(),
        reset_at=strike(),
        disconnect_after=strike(),
    )

    def log(**entry):
        with open(log_path, "a") as handle:
            handle.write(json.dumps({"seed": int(seed), **entry}) + "\\n")

    def watch(emulator, truth):
        fd = os.open(gap_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        lowest = math.inf
        while True:
            gap = truth.true_gap_mm(emulator.carriage_mm())
            if gap < lowest:
                lowest = gap
                os.write(fd, f"{gap!r}\\n".encode())
            time.sleep(0.0005)

    @contextlib.contextmanager
    def devices(profile, home):
        with open_sim_rig(profile, faults=faults) as rig:
            threading.Thread(target=watch, args=(rig.stage.emulator, rig.truth), daemon=True).start()
            rig.start(home)
            yield Devices(rig.stage, rig.camera, rig.write_truth)

    log(event="start", faults={k: v for k, v in vars(faults).items() if v and k != "stall_fraction"})
    resume = os.path.exists(os.path.join(run_dir, "run.json"))
    try:
        status = run_acquisition(load_profile(profile_path), __import__("pathlib").Path(run_dir),
                                 resume=resume, devices=devices)
        log(event="end", state=status.state.value, reason=status.reason.value, message=status.message)
    except Exception as error:
        log(event="end", state="refused", reason=type(error).__name__, message=str(error))
    """
)


def _profile_data(camera_faults: dict) -> dict:
    return {
        "sensor": {"shape": [24, 32]},
        "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.03},
        # The stage reads 0 at a gap of 3 mm: homing (to reading 0) keeps the sensor off the mask.
        "geometry": {"gap_at_stage_zero_mm": 3.0, "gap_per_stage_mm": 1.0},
        "plan": {
            "gap_near_mm": 5.0,
            "gap_far_mm": 10.0,
            "n_positions": N_POSITIONS,
            "n_dark": 1,
            "settle_s": 0.02,
            "retries": 3,
        },
        "stage": {
            "kind": "grbl",
            "port": "sim",
            "soft_limits_mm": [1.0, 8.0],
            "reply_timeout_s": 0.3,
        },
        "camera": {"kind": "sim", "frame_timeout_s": 1.0},
        "sim": {
            "seed": 5,
            "time_scale": 0.1,
            "scene": {"kind": "points", "positions_mm": [[0.2, -0.1, 40.0]]},
            "truth": {"backlash_mm": 0.01, "steps_error_rel": 0.002, "gap_error_mm": 0.1},
            "noise": {"shot_noise": False, "read_noise": False},
            "camera_faults": camera_faults,
        },
    }


def _spawn(tmp_path: Path, profile: Path, run_dir: Path, seed: int, rate: float, log="log"):
    child = tmp_path / "child.py"
    if not child.exists():
        child.write_text(CHILD)
    argv = [str(profile), str(run_dir), str(tmp_path / f"{log}.jsonl"), str(tmp_path / "gaps.txt")]
    return subprocess.Popen(
        [sys.executable, str(child), *argv, str(seed), str(rate)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _committed(run_dir: Path) -> dict[tuple[str, int], str]:
    """Every frame the run says it has, each verified; {} when there is no run yet."""
    if not (run_dir / RECORD_NAME).exists():
        return {}
    run = open_run(run_dir)
    assert run.verify() == [], run.verify()
    assert run.status != "running", "a dead session left a run that reads as running"
    return {(e["kind"], int(e["index"])): e["sha256"] for e in run.journal}


@pytest.mark.slow
@pytest.mark.stress
def test_random_sigkills_with_faults_lose_nothing(tmp_path):
    master = random.Random(int(os.environ.get("ZCAM_STRESS_SEED", "20240611")))
    captures = range(2 * (N_POSITIONS + 1))
    camera_faults = {
        kind: sorted({k for k in captures if master.random() < RATE} or {master.choice(captures)})
        for kind in ("drop_captures", "stale_captures")
    }
    profile = tmp_path / "rig.toml"
    profile.write_text(toml_text.dumps(_profile_data(camera_faults)), encoding="utf-8")
    clean_profile = tmp_path / "clean.toml"
    clean_profile.write_text(toml_text.dumps(_profile_data({})), encoding="utf-8")

    started = time.monotonic()
    clean = _spawn(tmp_path, clean_profile, tmp_path / "clean", 0, 0.0, log="clean")
    assert clean.wait(timeout=120) == 0, clean.stderr.read()
    session_s = time.monotonic() - started
    assert open_run(tmp_path / "clean").status == "completed"

    reference = open_run(tmp_path / "clean").verified()
    kills, sessions, runs, outcomes = 0, 0, 0, Counter()
    kill_moments: list[str] = []
    run_dir, seen = tmp_path / "run0", {}
    while sessions < MAX_SESSIONS:
        sessions += 1
        seed = master.randrange(1 << 30)
        child = _spawn(tmp_path, profile, run_dir, seed, RATE)
        delay_s = master.uniform(0.0, 1.2 * session_s)
        if kills < N_KILLS:
            try:
                child.wait(timeout=delay_s)
            except subprocess.TimeoutExpired:
                os.kill(child.pid, signal.SIGKILL)
                kills += 1
        child.wait(timeout=120)
        child.stderr.close()
        now = _committed(run_dir)
        if child.returncode == -signal.SIGKILL:
            kill_moments.append(f"{delay_s:.1f}:{len(now)}")
        lost = {slot for slot, digest in seen.items() if now.get(slot) != digest}
        assert not lost, f"session {sessions} lost or changed committed frames {sorted(lost)}"
        seen = now
        log = tmp_path / "log.jsonl"
        last = json.loads(log.read_text().splitlines()[-1]) if log.exists() else {}
        if last.get("seed") != seed or last["event"] != "end":
            continue
        outcomes[last["state"], f"{last['reason']}: {last['message']}"] += 1
        if last["state"] == "completed":
            # This run is done: bit for bit the clean one. The next kills go to a new run.
            run = open_run(run_dir).verified()
            assert run.status == "completed"
            np.testing.assert_array_equal(run.completed(), reference.completed())
            np.testing.assert_array_equal(run.completed("dark"), reference.completed("dark"))
            np.testing.assert_array_equal(run.readback_mm, reference.readback_mm)
            runs += 1
            if kills >= N_KILLS:
                break
            run_dir, seen = tmp_path / f"run{runs}", {}
    assert kills == N_KILLS and last["state"] == "completed"
    lowest_gap_mm = min(float(g) for g in (tmp_path / "gaps.txt").read_text().split())
    assert lowest_gap_mm > 0

    print(f"\ncamera faults (capture numbers, every session): {camera_faults}", end="")
    _report(tmp_path, runs, sessions, kills, outcomes, kill_moments, lowest_gap_mm, started)


FAULT_WORDS = (
    ("ALARM", "stall (ALARM)"),
    ("reset", "controller reset"),
    ("read failed", "disconnect"),
    ("write failed", "disconnect"),
    ("disconnect", "disconnect"),
    ("StageTimeout", "dropped reply"),
    ("no reply", "dropped reply"),
    ("timed out", "dropped reply"),
    ("StageRejected", "corrupted reply"),
    ("rejected", "corrupted reply"),
    ("CameraTimeout", "camera drop"),
    ("StaleFrame", "camera stale"),
)


def _fault_class(text: str) -> str:
    return next((name for word, name in FAULT_WORDS if word in text), text[:60])


def _report(tmp_path, runs, sessions, kills, outcomes, kill_moments, lowest_gap_mm, started):
    """Print what struck and what came of it (visible with -s)."""
    retried = Counter(
        _fault_class(attempt["error"])
        for k in range(runs)
        for entry in read_journal(tmp_path / f"run{k}" / JOURNAL_NAME)
        for attempt in entry.get("failed_attempts", [])
    )
    ended = Counter()
    for (state, message), count in outcomes.items():
        ended[f"{state}: {_fault_class(message) if state != 'completed' else 'completed'}"] += count
    elapsed_s = time.monotonic() - started
    print(f"\nstress: {runs} runs, {sessions} sessions, {kills} SIGKILLs, {elapsed_s:.0f} s")
    print(f"kills (delay s: frames committed after it): {' '.join(kill_moments)}")
    print(f"faults retried within a session (committed frames' journal): {dict(retried)}")
    print(f"sessions that ended by themselves: {dict(ended)}")
    print(
        f"lowest true gap {lowest_gap_mm:.3f} mm; committed frames lost 0; final run bit-identical"
    )
