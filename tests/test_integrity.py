"""Nothing that says "completed" has lost anything (issue 12 §2, §3): acquisitions on the
simulated rig (the real GRBL driver over a pty, the virtual camera) into real run folders.

A full disk is made for real where the sandbox allows it: the run is acquired by a child
process in a private mount namespace (`unshare -rm`) onto a tmpfs of a few dozen KiB, so the
kernel itself refuses the writes (a short write, then ENOSPC). Where `unshare` or `mount` is not
permitted those tests skip, and the same failures are also produced here by mocking `os.write`
(each mocked test says so). The check that `--out` is refused before any device opens uses a
device opener that records whether it was called: the refusal must come first.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from zcam.config import toml_text
from zcam.config.errors import InputError
from zcam.config.profile import validate_profile
from zcam.rig import errors
from zcam.rig.cli import main
from zcam.rig.engine import FinishReason, RunState
from zcam.rig.plan import checked_plan
from zcam.rig.storage.inspect import inspect_run
from zcam.rig.storage.runs import JOURNAL_NAME, RECORD_NAME, RunWriter, open_run, read_journal
from zcam.rig.workflows.acquire import run_acquisition

N_POSITIONS = 8
SHAPE = (24, 32)


def _profile_data(**plan):
    return {
        "sensor": {"shape": list(SHAPE)},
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
        },
    }


def _profile(**plan):
    return validate_profile(_profile_data(**plan))


def _check_complete(run_dir: Path, n_positions: int = N_POSITIONS) -> None:
    run = open_run(run_dir)
    assert run.status == "completed"
    assert run.verify() == [] and run.missing() == []
    assert sorted(e["index"] for e in run.journal) == list(range(n_positions))
    run.verified()


class RecordingOpener:
    """A device opener that records whether it was asked for the devices, then opens them."""

    def __init__(self):
        self.calls = 0

    @contextlib.contextmanager
    def __call__(self, profile, home):
        from zcam.rig.devices.opener import open_devices

        self.calls += 1
        with open_devices(profile, home) as rig:
            yield rig


# --- journal lines are written whole, or the frame fails --------------------------------------


def test_a_short_journal_write_is_completed_not_taken_as_success(tmp_path, mocker):
    # Mocked at os.write: the kernel returns short writes at will (a signal, a pipe, a full
    # page cache), which cannot be produced on demand. Every journal write puts out at most
    # 100 bytes; the writer must loop until the whole line is there.
    real_write = os.write

    def short_journal_writes(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(JOURNAL_NAME):
            return real_write(fd, bytes(data[:100]))
        return real_write(fd, data)

    mocker.patch.object(os, "write", side_effect=short_journal_writes)
    status = run_acquisition(_profile(), tmp_path / "run")
    mocker.stopall()
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run")
    assert (tmp_path / "run" / JOURNAL_NAME).read_bytes().count(b"\n") == N_POSITIONS


def test_a_journal_line_cut_short_by_a_full_disk_fails_the_run_and_is_removed(tmp_path, mocker):
    # Mocked at os.write (the real full disk is the tmpfs test below): the 4th journal line
    # gets 196 of its bytes out, then the disk is full. On today's main the line stayed torn
    # and the run said "completed".
    real_write = os.write
    lines = {"n": 0}

    def full_in_line_4(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(JOURNAL_NAME):
            if bytes(data[:8]) == b'{"kind":':
                lines["n"] += 1
            if lines["n"] == 4:
                if bytes(data[:8]) == b'{"kind":':
                    return real_write(fd, bytes(data[:196]))
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    mocker.patch.object(os, "write", side_effect=full_in_line_4)
    status = run_acquisition(_profile(), tmp_path / "run")
    mocker.stopall()
    assert status.state is RunState.FAILED and status.reason is FinishReason.STORAGE_ERROR
    assert "journal.jsonl" in status.message and "No space left" in status.message
    data = (tmp_path / "run" / JOURNAL_NAME).read_bytes()
    assert data.endswith(b"\n") and data.count(b"\n") == 3
    run = open_run(tmp_path / "run")
    assert run.status == "interrupted" and not run.journal_torn and run.verify() == []
    status = run_acquisition(_profile(), tmp_path / "run", resume=True)
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run")


def test_enospc_on_the_final_record_fails_the_command_and_resume_completes_it(
    tmp_path, mocker, capsys
):
    # Mocked at os.write (the real full disk is the tmpfs test below): every frame is
    # committed, then the write of run.json that says "completed" fails with ENOSPC.
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(toml_text.dumps(_profile_data()), encoding="utf-8")
    real_write = os.write

    def full_at_the_completed_record(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(f".{RECORD_NAME}.tmp") and (
            b'"status": "completed"' in bytes(data)
        ):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    patch = mocker.patch.object(os, "write", side_effect=full_at_the_completed_record)
    code = main(["-q", "acquire", str(profile_path), "--out", str(tmp_path / "run")])
    mocker.stop(patch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1, err
    assert len(err) == 1 and "run.json" in err[0] and "No space left" in err[0], err
    assert "--resume" in err[0]
    run = open_run(tmp_path / "run")
    assert run.recorded_status == "running" and run.status == "interrupted"
    assert run.verify() == [] and run.missing() == []
    assert not list((tmp_path / "run").glob(".*.tmp"))
    # Resuming needs no device: every frame is there; the record is written.
    opener = RecordingOpener()
    status = run_acquisition(load(profile_path), tmp_path / "run", resume=True, devices=opener)
    assert status.state is RunState.COMPLETED and opener.calls == 0
    _check_complete(tmp_path / "run")


def load(path):
    from zcam.config.profile import load_profile

    return load_profile(path)


# --- a real full disk: tmpfs in a private mount namespace --------------------------------------


def _namespace_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt 2>/dev/null"],
        capture_output=True,
    )
    return probe.returncode == 0


NAMESPACE = _namespace_available()
needs_namespace = pytest.mark.skipif(
    not NAMESPACE, reason="unshare -rm / mount tmpfs not permitted here (the mocked tests stand in)"
)


def _in_small_fs(tmp_path: Path, size_kib: int, script: str) -> subprocess.CompletedProcess:
    """Run `script` (sh) with $FS a fresh tmpfs of `size_kib` KiB; $KEEP survives it."""
    fs = tmp_path / "fs"
    fs.mkdir(exist_ok=True)
    keep = tmp_path / "keep"
    keep.mkdir(exist_ok=True)
    command = f"mount -t tmpfs -o size={size_kib}k tmpfs {fs} && {script}"
    env = {**os.environ, "FS": str(fs), "KEEP": str(keep), "PYTHON": sys.executable}
    return subprocess.run(
        ["unshare", "-rm", "sh", "-c", command],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


@pytest.mark.slow
@pytest.mark.e2e
@needs_namespace
@pytest.mark.parametrize("size_kib", [28, 44, 68, 100])
def test_a_disk_that_fills_up_mid_run_fails_it_and_loses_nothing(tmp_path, size_kib):
    # 16 frames of 1.5 KiB, a 6 KiB journal whose lines cross page boundaries, an 8 KiB
    # run.json replaced at each session's start and end (so it needs room for two): the disk
    # fills at a different write for each size (tmpfs pages of 4 KiB, the OME-Zarr layout):
    # the first session's record, a chunk, a journal line, the last record.
    # Whatever the write: exit 1 with one line, nothing torn, nothing that says "running"
    # (a run whose first session could not be recorded stays as created, without a frame),
    # every journalled frame verifies; copied to a roomier disk, the run resumes to completion.
    n_positions = 16
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(
        toml_text.dumps(_profile_data(n_positions=n_positions)), encoding="utf-8"
    )
    script = textwrap.dedent(
        f"""
        "$PYTHON" -m zcam -q acquire {profile_path} --out "$FS/run" 2>"$KEEP/err"
        echo $? > "$KEEP/code"
        cp -a "$FS/run" "$KEEP/run"
        """
    )
    result = _in_small_fs(tmp_path, size_kib, script)
    assert result.returncode == 0, result.stderr
    code = int((tmp_path / "keep" / "code").read_text())
    err = (tmp_path / "keep" / "err").read_text().strip().splitlines()
    assert code == 1, err
    assert len(err) == 1 and "No space left" in err[0] and "Traceback" not in err[0], err
    run_dir = tmp_path / "keep" / "run"
    run = open_run(run_dir)
    assert run.status == "interrupted" or (run.status == "created" and not run.journal)
    assert not run.journal_torn and run.verify() == []
    assert not run.journal or (run_dir / JOURNAL_NAME).read_bytes().endswith(b"\n")
    if len(run.journal) < n_positions:
        assert inspect_run(run_dir)["problems"], "missing frames are problems once nothing runs"
    else:
        assert "run.json" in err[0]
    status = run_acquisition(_profile(n_positions=n_positions), run_dir, resume=True)
    assert status.state is RunState.COMPLETED
    _check_complete(run_dir, n_positions)
    print(f"{size_kib} KiB: {len(run.journal)} frames committed; {err[0]}")


@pytest.mark.slow
@pytest.mark.e2e
@needs_namespace
def test_a_disk_full_at_the_final_record_fails_the_command(tmp_path):
    # Real ENOSPC: once the last frame is committed, the child fills its tmpfs to the last
    # byte, so the run.json that says "completed" cannot be written.
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(toml_text.dumps(_profile_data()), encoding="utf-8")
    child = textwrap.dedent(
        f"""
        import os, sys
        from zcam.rig import engine
        from zcam.rig.cli import main

        teardown = engine.Engine._teardown

        def fill_then_teardown(self, reason, error):
            self._frames.flush()
            fd = os.open(os.path.join(os.environ["FS"], "filler"), os.O_WRONLY | os.O_CREAT)
            try:
                while os.write(fd, b"x" * 512):
                    pass
            except OSError:
                pass
            os.close(fd)
            return teardown(self, reason, error)

        engine.Engine._teardown = fill_then_teardown
        sys.exit(main(["-q", "acquire", {str(profile_path)!r}, "--out", os.environ["FS"] + "/run"]))
        """
    )
    (tmp_path / "child.py").write_text(child)
    script = f'"$PYTHON" {tmp_path / "child.py"} 2>"$KEEP/err"; echo $? > "$KEEP/code"; rm "$FS/filler"; cp -a "$FS/run" "$KEEP/run"'
    result = _in_small_fs(tmp_path, 512, script)
    assert result.returncode == 0, result.stderr
    err = (tmp_path / "keep" / "err").read_text().strip().splitlines()
    assert int((tmp_path / "keep" / "code").read_text()) == 1, err
    assert len(err) == 1 and "run.json" in err[0] and "No space left" in err[0], err
    run = open_run(tmp_path / "keep" / "run")
    assert run.recorded_status == "running" and run.status == "interrupted"
    assert run.verify() == [] and run.missing() == []
    status = run_acquisition(_profile(), tmp_path / "keep" / "run", resume=True)
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "keep" / "run")


# --- folders left by a kill, and --out checked before any device --------------------------------


def _leftover(path: Path, kind: str) -> None:
    """What today's main leaves when killed right after `mkdir` (or a hand-made empty folder)."""
    path.mkdir()
    if kind == "arrays":
        (path / ".lock").touch()
        (path / "frames.zarr").mkdir()
        (path / "frames.zarr" / "zarr.json").write_text("{}")


@pytest.mark.parametrize("kind", ["empty", "arrays"])
@pytest.mark.parametrize("resume", [False, True])
def test_a_folder_left_by_a_kill_before_run_json_is_replaced_with_a_message(tmp_path, kind, resume):
    _leftover(tmp_path / "run", kind)
    with pytest.warns(UserWarning, match="without run.json and without frames.*replacing it"):
        status = run_acquisition(_profile(), tmp_path / "run", resume=resume)
    assert status.state is RunState.COMPLETED
    _check_complete(tmp_path / "run")
    assert [s["kind"] for s in open_run(tmp_path / "run").record["sessions"]] == ["start"]


def test_a_start_killed_before_its_record_leaves_no_run_folder(tmp_path, mocker):
    # The process dies (here: KeyboardInterrupt) while the new folder's record is written.
    profile = _profile()
    mocker.patch.object(RunWriter, "save_record", side_effect=KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        RunWriter.create(tmp_path / "run", profile, checked_plan(profile), SHAPE, np.uint16)
    assert list(tmp_path.iterdir()) == []


def _refused(tmp_path, out, resume=False, match=""):
    opener = RecordingOpener()
    with pytest.raises(InputError, match=match):
        run_acquisition(_profile(), out, resume=resume, devices=opener)
    assert opener.calls == 0, "a device was opened before --out was refused"


def test_out_is_checked_before_any_device_opens(tmp_path):
    _refused(tmp_path, tmp_path / "no" / "run", match=r"parent folder .* does not exist")
    (tmp_path / "file").write_text("not a folder")
    _refused(tmp_path, tmp_path / "file", match="already exists")
    _refused(tmp_path, tmp_path / "file", resume=True, match="expected a run folder.*got a file")
    _refused(tmp_path, tmp_path / "file" / "run", match="is not a folder")
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("data")
    _refused(tmp_path, tmp_path / "taken", match="already exists")
    _refused(tmp_path, tmp_path / "taken", resume=True, match="not a run folder")
    _refused(tmp_path, tmp_path / "none", resume=True, match="no such run to resume")
    assert run_acquisition(_profile(), tmp_path / "done").state is RunState.COMPLETED
    _refused(tmp_path, tmp_path / "done", resume=True, match="already completed")


@pytest.mark.slow
@needs_namespace
def test_a_read_only_out_is_refused_before_any_device_opens(tmp_path):
    # A real read-only file system (tmpfs mounted ro in a private namespace).
    profile_path = tmp_path / "rig.toml"
    profile_path.write_text(toml_text.dumps(_profile_data()), encoding="utf-8")
    script = textwrap.dedent(
        f"""
        mount -o remount,ro "$FS" || exit 9
        "$PYTHON" -m zcam -q acquire {profile_path} --out "$FS/run" 2>"$KEEP/err"
        echo $? > "$KEEP/code"
        ls -A "$FS" > "$KEEP/listing"
        """
    )
    result = _in_small_fs(tmp_path, 64, script)
    assert result.returncode == 0, result.stderr
    err = (tmp_path / "keep" / "err").read_text().strip().splitlines()
    assert int((tmp_path / "keep" / "code").read_text()) == 2, err
    assert len(err) == 1 and "Read-only file system" in err[0], err
    # The sim rig writes truth.json and homes once it is opened: nothing happened.
    assert (tmp_path / "keep" / "listing").read_text() == ""


# --- after any stop the record never says "running" while nothing runs --------------------------


def test_a_killed_run_reads_as_interrupted_and_its_missing_frames_are_problems(tmp_path, capsys):
    # What SIGKILL leaves: run.json says "running", no process holds the lock, frames 0-2 are
    # committed. (The subprocess SIGKILL tests in test_reliability and the stress test make
    # it for real.)
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    writer.begin_session("start", {"stage": "emulated"})
    for event in plan.events[:3]:
        frame = np.full(SHAPE, event.index, np.uint16)
        writer.write_frame(event, frame, {"readback_mm": event.target_mm, "commanded_mm": 0.0})
    assert open_run(tmp_path / "run").status == "running"  # the writer holds the lock
    assert inspect_run(tmp_path / "run")["problems"] == []
    writer.close()
    run = open_run(tmp_path / "run")
    assert run.recorded_status == "running" and run.status == "interrupted"
    summary = inspect_run(tmp_path / "run")
    assert summary["status"] == "interrupted"
    assert summary["problems"] == ["5 planned frames missing: frames 3-7 (not taken)"]
    assert main(["inspect", str(tmp_path / "run")]) == 3
    assert "status: interrupted" in capsys.readouterr().out
    with pytest.raises(errors.DamagedRun, match=r"frames 3-7 \(not taken\)"):
        run.verified()


def test_a_torn_last_line_is_reported_and_its_frame_redone_on_resume(tmp_path):
    # Frame 5's chunk is on disk but its journal line was cut off mid-write by a crash.
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    for event in plan.events[:6]:
        writer.write_frame(event, np.full(SHAPE, 7, np.uint16), {"readback_mm": event.target_mm})
    writer.end_session("completed")
    writer.close()
    journal = tmp_path / "run" / JOURNAL_NAME
    data = journal.read_bytes()
    journal.write_bytes(data[: data.rindex(b"\n", 0, -1) + 1 + 150])
    run = open_run(tmp_path / "run")
    assert run.journal_torn and [e["index"] for e in run.journal] == [0, 1, 2, 3, 4]
    problems = inspect_run(tmp_path / "run")["problems"]
    assert any("last line is cut off" in p for p in problems), problems
    assert any("frames 5-7" in p for p in problems), problems
    with pytest.raises(errors.DamagedRun, match=r"frames 5-7"):
        run.verified()
    resumed, retake = RunWriter.resume(tmp_path / "run", profile)
    assert retake == [] and not resumed.is_done(plan.events[5])
    assert journal.read_bytes().endswith(b"\n") and journal.read_bytes().count(b"\n") == 5
    for event in plan.events[5:]:
        resumed.write_frame(event, np.full(SHAPE, 9, np.uint16), {"readback_mm": event.target_mm})
    resumed.end_session("completed")
    resumed.close()
    assert [e["index"] for e in read_journal(journal)] == list(range(N_POSITIONS))
    run = open_run(tmp_path / "run").verified()
    np.testing.assert_array_equal(run.completed()[5], np.full(SHAPE, 9, np.uint16))


# --- frames are what the camera saw -------------------------------------------------------------


def test_saturated_frames_are_counted_shown_by_inspect_and_warned_about(tmp_path, capsys):
    data = _profile_data()
    data["sim"]["camera_faults"] = {"saturate_captures": [3]}
    profile = validate_profile(data)
    assert run_acquisition(profile, tmp_path / "run").state is RunState.COMPLETED
    run = open_run(tmp_path / "run")
    stored = np.asarray(run.frames[3])
    full_scale = 2**profile.sensor.bit_depth - 1
    assert run.saturated() == {3: int(np.count_nonzero(stored >= full_scale))}
    assert run.saturated()[3] > 0
    assert main(["inspect", "--json", str(tmp_path / "run")]) == 0
    assert json.loads(capsys.readouterr().out)["saturated_frames"] == {"3": run.saturated()[3]}
    import zcam

    with pytest.warns(UserWarning, match=r"1 of 8 frames have saturated pixels.*frame 3"):
        zcam.calibrate(tmp_path / "run", ideal=True, source_depth_mm=40.0)


def test_reconstruct_warns_about_saturated_frames(tmp_path):
    import zcam
    from zcam.calib.record import ideal_calibration

    data = _profile_data(n_positions=4)
    data["sim"]["camera_faults"] = {"saturate_captures": [1]}
    data["recon"] = {"depth_near_mm": 20.0, "depth_far_mm": 60.0, "iterations": 1}
    profile = validate_profile(data)
    assert run_acquisition(profile, tmp_path / "run").state is RunState.COMPLETED
    run = open_run(tmp_path / "run")
    calibration = ideal_calibration(
        run.readback_mm, run.gaps_mm, profile.sensor.pixel_pitch_mm, SHAPE
    )
    with (
        pytest.warns(UserWarning, match=r"frames have saturated pixels.*frame 1"),
        pytest.warns(UserWarning, match=r"has no dark frames.*plan\.n_dark"),
    ):
        zcam.reconstruct(run, calibration, solver="tikhonov", iterations=1, progress=False)


def test_a_camera_that_delivers_fewer_bits_than_the_sensor_is_refused(tmp_path):
    from zcam.rig.devices.camera import check_camera_frames

    class EightBit:
        name = "opencv:frame_%03d.png"
        shape = SHAPE
        dtype = np.dtype(np.uint8)

    with pytest.raises(InputError, match=r"delivers uint8 frames.*bit_depth = 12.*lost"):
        check_camera_frames(EightBit(), _profile().sensor)
