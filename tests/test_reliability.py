"""Reliability acceptance: the real GRBL driver against the emulator over a pty, the virtual
camera, and real run folders (issue 4, items 1-6).

Emulators that a test must keep across a reconnection are started here with the settings the
factory uses (rates and accelerations from the profile, mechanics from the sim truth) and a boot
window that surely swallows the driver's wake-up bytes, so the emulator's command numbers follow
from its received-bytes log (lines counted from `$I`) and a fault can be aimed at one exact line
found in a clean run. Only the full disk is mocked (at os.write): it cannot be produced for real
here.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from zcam.config import toml_text
from zcam.config.errors import InputError
from zcam.config.profile import load_profile, validate_profile
from zcam.rig.devices.simulated import open_sim_rig, profile_truth
from zcam.rig.engine import FinishReason, RunState
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import JOURNAL_NAME, open_run, read_journal
from zcam.rig.workflows.acquire import run_acquisition
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator

N_POSITIONS = 8
MOTION = (b"G0", b"G1", b"$J", b"$H")


def _profile_data(**plan):
    return {
        "sensor": {"shape": [24, 32]},
        "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.03},
        "plan": {
            "gap_near_mm": 5.0,
            "gap_far_mm": 10.0,
            "n_positions": N_POSITIONS,
            "settle_s": 0.0,
            "retries": 2,
            **plan,
        },
        "stage": {
            "kind": "grbl",
            "port": "sim",
            "soft_limits_mm": [4.0, 11.0],
            "reply_timeout_s": 0.3,
        },
        "camera": {"kind": "sim", "frame_timeout_s": 1.0},
        "sim": {
            "seed": 3,
            "time_scale": 0.05,
            "scene": {"kind": "points", "positions_mm": [[0.2, -0.1, 40.0]]},
            "truth": {"backlash_mm": 0.01, "steps_error_rel": 0.002},
        },
    }


def _profile(**plan):
    return validate_profile(_profile_data(**plan))


def _emulator(profile, faults=None) -> GrblEmulator:
    truth = profile_truth(profile)
    settings = grbl_emulator_settings(
        profile.stage,
        time_scale=profile.sim.time_scale,
        steps_error_rel=truth.steps_error_rel,
        backlash_mm=truth.backlash_mm,
        boot_s=0.1,
    )
    emulator = GrblEmulator(settings, faults)
    emulator.start()
    return emulator


def _on(emulator):
    """A device opener for `run_acquisition` that connects to a running emulator."""

    @contextlib.contextmanager
    def open_devices(profile, home):
        with open_sim_rig(profile, emulator=emulator) as rig:
            rig.start(home)
            yield rig

    return open_devices


def _line_number(received: bytes, needle: bytes, occurrence: int) -> tuple[int, int]:
    """(command number, byte offset) of the `occurrence`-th line containing `needle`.

    The driver sends only real-time `?` until the controller has booted, so every line it sent
    counts, from 1.
    """
    offset = -1
    for _ in range(occurrence):
        offset = received.index(needle, offset + 1)
    prefix = bytes(b for b in received[:offset] if b not in b"?!~\x18")
    return prefix.count(b"\r") + prefix.count(b"\n") + 1, offset


def _target_move(frame: int) -> int:
    """Which G1 line is the target move of plan frame `frame` (approach and target per frame)."""
    return 2 * frame + 2


def _check_complete(run_dir: Path, profile) -> None:
    """Every planned frame once, every checksum good, positions as planned."""
    run = open_run(run_dir)
    assert run.status == "completed"
    assert run.verify() == []
    raw = read_journal(run_dir / JOURNAL_NAME)
    assert sorted(e["index"] for e in raw) == list(range(N_POSITIONS))
    frames = checked_plan(profile).frames
    tolerance = profile.stage.position_tolerance_mm
    for entry in run.journal:
        event = next(e for e in frames if e.index == entry["index"])
        assert entry["commanded_mm"] == event.target_mm
        assert abs(entry["readback_mm"] - event.target_mm) <= tolerance
        assert entry["gap_mm"] == event.gap_mm


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A fault-free run on an emulator: its log gives the command numbers to aim faults at."""
    profile = _profile()
    run_dir = tmp_path_factory.mktemp("clean") / "run"
    emulator = _emulator(profile)
    try:
        status = run_acquisition(profile, run_dir, devices=_on(emulator))
    finally:
        emulator.stop()
    assert status.state is RunState.COMPLETED
    return profile, run_dir, emulator.received


def test_clean_run_frames_show_the_truth_positions(clean):
    # The camera renders at the emulator's true carriage; the frames of a stack differ from
    # plane to plane and every checksum verifies.
    profile, run_dir, _ = clean
    _check_complete(run_dir, profile)
    run = open_run(run_dir)
    assert all(not np.array_equal(run.frames[k], run.frames[k + 1]) for k in range(N_POSITIONS - 1))
    assert (run_dir / "truth.json").exists()


@pytest.mark.parametrize("fault", ["drop_reply_to", "corrupt_reply_to"])
def test_a_dropped_or_corrupted_reply_is_retried_and_journalled(clean, tmp_path, fault):
    profile, _, received = clean
    command, _ = _line_number(received, b"G53 G1", _target_move(3))
    emulator = _emulator(profile, Faults(**{fault: command}))
    try:
        status = run_acquisition(profile, tmp_path / "run", devices=_on(emulator))
    finally:
        emulator.stop()
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run", profile)
    entries = {e["index"]: e for e in open_run(tmp_path / "run").journal}
    assert entries[3]["attempts"] == 2
    expected = "StageTimeout" if fault == "drop_reply_to" else "StageRejected"
    assert expected in entries[3]["failed_attempts"][0]["error"]
    assert all(entries[k]["attempts"] == 1 for k in entries if k != 3)


@pytest.mark.parametrize(
    "fault, failure",
    [("reset_at", "controller reset mid-session"), ("disconnect_after", "read failed")],
)
def test_a_reset_or_disconnect_stops_the_run_and_resume_completes(clean, tmp_path, fault, failure):
    # The fault hits frame 4's target move: a reset discards that line; a disconnect pulls the
    # cable right after its `ok`, so the driver's next line (the `G4 P0` sync) goes nowhere.
    profile, _, received = clean
    command, _ = _line_number(received, b"G53 G1", _target_move(4))
    emulator = _emulator(profile, Faults(**{fault: command}))
    run_dir = tmp_path / "run"
    try:
        status = run_acquisition(profile, run_dir, devices=_on(emulator))
        log = emulator.received
        assert status.state is RunState.FAILED and status.reason is FinishReason.STAGE_ERROR
        assert failure in status.message
        # No motion is commanded after the faulty line (the last G1 the controller received).
        _, offset = _line_number(log, b"G53 G1", _target_move(4))
        after = log[offset + len(b"G53 G1") :]
        assert not any(word in after for word in MOTION), after
        assert os.path.exists(emulator.port) is (fault == "reset_at")
        run = open_run(run_dir)
        assert run.status == "interrupted"
        assert run.verify() == []
        assert [e["index"] for e in run.journal] == [0, 1, 2, 3]
        # Reconnect (the cable plugged back in: a new port; the carriage stayed where it was),
        # home, resume.
        if fault == "disconnect_after":
            emulator.replug()
        status = run_acquisition(profile, run_dir, resume=True, home=True, devices=_on(emulator))
    finally:
        emulator.stop()
    assert status.state is RunState.COMPLETED
    _check_complete(run_dir, profile)
    assert [s["kind"] for s in open_run(run_dir).record["sessions"]] == ["start", "resume"]


def _zcam() -> list[str]:
    return [sys.executable, "-m", "zcam"]


@pytest.mark.slow
@pytest.mark.e2e
def test_sigkill_at_a_random_frame_then_resume(tmp_path):
    data = _profile_data(settle_s=0.1)
    data["sim"]["time_scale"] = 0.2
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(toml_text.dumps(data), encoding="utf-8")
    profile = load_profile(profile_path)
    run_dir = tmp_path / "run"
    kill_after = random.Random().randint(1, N_POSITIONS - 3)
    command = [*_zcam(), "-q", "acquire", str(profile_path), "--out", str(run_dir)]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    journal = run_dir / JOURNAL_NAME
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and child.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= kill_after:
            break
        time.sleep(0.002)
    assert child.poll() is None, f"the run ended before the kill: {child.stderr.read()!r}"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    child.stderr.close()
    run = open_run(run_dir)
    # run.json still says "running", but nothing holds the run: it reads as interrupted, and
    # its missing frames are problems.
    assert run.recorded_status == "running" and run.status == "interrupted"
    assert 0 < len(run.journal) < N_POSITIONS, f"killed after {kill_after}"
    inspected = subprocess.run([*_zcam(), "inspect", str(run_dir)], capture_output=True, text=True)
    assert inspected.returncode == 3 and "planned frames missing" in inspected.stdout
    resumed = subprocess.run([*command, "--resume"], capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    _check_complete(run_dir, profile)


@pytest.mark.slow
@pytest.mark.e2e
def test_ctrl_c_stops_the_stage_keeps_every_frame_and_says_how_to_resume(tmp_path):
    data = _profile_data(settle_s=0.1)
    data["sim"]["time_scale"] = 0.2
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(toml_text.dumps(data), encoding="utf-8")
    profile = load_profile(profile_path)
    run_dir = tmp_path / "run"
    command = [*_zcam(), "-q", "acquire", str(profile_path), "--out", str(run_dir)]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    journal = run_dir / JOURNAL_NAME
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and child.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= 2:
            break
        time.sleep(0.002)
    assert child.poll() is None, f"the run ended before Ctrl-C: {child.stderr.read()!r}"
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    assert child.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in err, err
    run = open_run(run_dir)
    assert run.status == "interrupted"
    assert run.verify() == [] and 0 < len(run.journal) < N_POSITIONS
    resumed = subprocess.run([*command, "--resume"], capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    _check_complete(run_dir, profile)


def test_dark_events_close_the_shutter_so_darks_hold_only_the_offset(tmp_path):
    profile = _profile(n_dark=2)
    status = run_acquisition(profile, tmp_path / "run")
    assert status.state is RunState.COMPLETED
    run = open_run(tmp_path / "run")
    assert run.verify() == []
    offset = profile.sim.noise.dark_offset_adu
    darks = np.stack([np.asarray(run.darks[k], dtype=np.float64) for k in range(2)])
    frames = np.stack([np.asarray(run.frames[k], dtype=np.float64) for k in range(N_POSITIONS)])
    assert abs(darks.mean() - offset) < 1.0  # read noise of ~1 ADU averages out
    assert frames.max(axis=(1, 2)).min() > darks.max() + 20  # the shutter opened for frames


def test_camera_timeout_and_stale_frame_are_retaken(tmp_path):
    data = _profile_data()
    data["sim"]["camera_faults"] = {"drop_captures": [2], "stale_captures": [4]}
    profile = validate_profile(data)
    status = run_acquisition(profile, tmp_path / "run")
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run", profile)
    run = open_run(tmp_path / "run")
    entries = {e["index"]: e for e in run.journal}
    # Captures 0, 1 are frames 0, 1; capture 2 times out (frame 2 is retaken by capture 3);
    # capture 4 repeats frame 2's image (frame 3 is retaken by capture 5).
    assert "CameraTimeout" in entries[2]["failed_attempts"][0]["error"]
    assert "StaleFrame" in entries[3]["failed_attempts"][0]["error"]
    assert [entries[k]["attempts"] for k in range(N_POSITIONS)] == [1, 1, 2, 2, 1, 1, 1, 1]
    assert not np.array_equal(run.frames[3], run.frames[2])


@pytest.mark.parametrize(
    "plan, stage, refusal",
    [
        # Near gap 4.02 mm: its approach 0.05 mm nearer (3.97 mm) leaves the [4, 11] limits.
        ({"gap_near_mm": 4.02}, {}, r"approach position 3\.9700 mm"),
        # An overshoot of 0.05 mm cannot take up 0.08 mm of backlash.
        ({"overshoot_mm": 0.05}, {"backlash_mm": 0.08}, r"overshoot_mm: expected at least"),
    ],
)
def test_an_unsafe_plan_is_refused_before_any_byte(tmp_path, plan, stage, refusal):
    data = _profile_data(**plan)
    data["stage"].update(stage)
    profile = validate_profile(data)
    emulator = _emulator(profile)
    try:
        with pytest.raises(InputError, match=refusal):
            run_acquisition(profile, tmp_path / "run", devices=_on(emulator))
        time.sleep(0.05)
        assert emulator.received == b""
    finally:
        emulator.stop()
    assert not (tmp_path / "run").exists()


def test_disk_full_while_writing_a_frame_then_resume(tmp_path, mocker):
    # Mocked: a full disk cannot be produced here. The write(2) of the 4th frame's chunk file
    # fails as a full disk makes it fail (OSError ENOSPC); every other write goes through.
    profile = _profile()
    real_write = os.write
    calls = {"chunks": 0}

    def write_until_full(fd, data):
        if "/frames.zarr/0/c/" in os.readlink(f"/proc/self/fd/{fd}"):
            calls["chunks"] += 1
            if calls["chunks"] == 4:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    patch = mocker.patch.object(os, "write", side_effect=write_until_full)
    status = run_acquisition(profile, tmp_path / "run")
    assert status.state is RunState.FAILED and status.reason is FinishReason.STORAGE_ERROR
    assert "No space left" in status.message
    run = open_run(tmp_path / "run")
    assert run.status == "interrupted"
    assert [e["index"] for e in run.journal] == [0, 1, 2]
    assert run.verify() == []
    mocker.stop(patch)
    status = run_acquisition(profile, tmp_path / "run", resume=True)
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run", profile)
