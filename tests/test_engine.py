"""The engine's state machine against small in-test fakes of a stage and a camera.

The fakes stand in for devices so the state machine can be driven through every branch
(the reliability tests run the real drivers against the emulators). The fake camera's frame
encodes the stage position it was taken at, so a test can check every stored frame against
the position the engine claims.
"""

from __future__ import annotations

import errno
import os
import signal
import threading
import time

import numpy as np
import pytest

from zcam.config.profile import validate_profile
from zcam.rig.engine import Engine, FinishReason, RunState
from zcam.rig.errors import CameraTimeout, StageDisconnected, StageTimeout
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter, open_run

SHAPE = (4, 5)


class FakeStage:
    name = "fake stage"
    firmware = "fake 1.0"
    soft_limits_mm = (4.0, 11.0)

    def __init__(self, faults=None):
        self.here = 0.0
        self.moves: list[float] = []
        self.stops = 0
        self.faults = dict(faults or {})  # move number -> exception or callable

    def move_to(self, position_mm, settle_s=0.0):
        number = len(self.moves)
        self.moves.append(position_mm)
        fault = self.faults.pop(number, None)
        if callable(fault) and not isinstance(fault, Exception):
            fault()
        elif fault is not None:
            raise fault
        self.here = position_mm
        return position_mm

    def position(self):
        return self.here

    def stop(self):
        self.stops += 1


class FakeCamera:
    name = "fake camera"
    shape = SHAPE
    dtype = np.dtype(np.uint16)

    def __init__(self, stage, faults=None):
        self.stage = stage
        self.frame_counter = 0
        self.live = True
        self.captures = 0
        self.faults = dict(faults or {})  # capture number -> "timeout" | "stale"
        self.last = None
        self._exposure = 0.0

    def exposure(self):
        return self._exposure

    def set_exposure(self, exposure_s):
        self._exposure = exposure_s
        return exposure_s

    def discard(self, n_frames):
        self.frame_counter += n_frames

    def capture(self, n_average=1, raw=False):
        number = self.captures
        self.captures += 1
        fault = self.faults.pop(number, None)
        if fault == "timeout":
            raise CameraTimeout(self.name, "capture", detail="no frame")
        if fault == "stale":
            return self.last.copy()
        if fault == "oserror":
            raise OSError(errno.EIO, "Input/output error", "/dev/video0")
        self.frame_counter += n_average
        if fault in BAD_FRAMES:
            return BAD_FRAMES[fault]()
        self.last = position_frame(self.stage.here)
        return self.last.copy()


BAD_FRAMES = {
    # A driver that hands over int32 values above 65535: a cast to uint16 would wrap them.
    "wraps": lambda: np.full(SHAPE, 70000, dtype=np.int32),
    "nan": lambda: np.full(SHAPE, np.nan, dtype=np.float32),
    "shape": lambda: np.zeros((SHAPE[0] + 1, SHAPE[1]), dtype=np.uint16),
    "dtype": lambda: np.zeros(SHAPE, dtype=np.float64),
}


def position_frame(position_mm: float) -> np.ndarray:
    return np.full(SHAPE, round(position_mm * 1000), dtype=np.uint16)


def _profile(**plan):
    return validate_profile(
        {
            "sensor": {"shape": list(SHAPE)},
            "plan": {
                "gap_near_mm": 5.0,
                "gap_far_mm": 8.0,
                "n_positions": 5,
                "settle_s": 0.0,
                **plan,
            },
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )


def _engine(tmp_path, stage_faults=None, camera_faults=None, profile=None, **kwargs):
    profile = profile or _profile()
    plan = checked_plan(profile)
    stage = FakeStage(stage_faults)
    camera = FakeCamera(stage, camera_faults)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    engine = Engine(stage, camera, writer, plan.events, retries=profile.plan.retries, **kwargs)
    return engine, stage, camera, plan


def _check_frames_match_positions(tmp_path):
    run = open_run(tmp_path / "run")
    for entry in run.journal:
        np.testing.assert_array_equal(
            run.frames[entry["index"]], position_frame(entry["readback_mm"])
        )
    assert run.verify() == []
    return run


def test_a_clean_run_visits_every_approach_then_target(tmp_path):
    engine, stage, _, plan = _engine(tmp_path)
    states = []
    engine.callbacks.append(lambda status: states.append(status.state))
    final = engine.run()
    engine.writer.close()
    assert final.state is RunState.COMPLETED and final.reason is FinishReason.COMPLETED
    expected = [p for e in plan.events for p in (e.approach_mm, e.target_mm)]
    assert stage.moves == expected
    assert stage.stops == 0
    assert states[0] is RunState.PREPARING and RunState.ACQUIRING in states
    assert states[-2:] == [RunState.FINISHING, RunState.COMPLETED]
    run = _check_frames_match_positions(tmp_path)
    assert run.status == "completed"
    np.testing.assert_allclose(run.readback_mm, [e.target_mm for e in plan.frames])


def test_a_stage_timeout_is_retried_and_journalled(tmp_path):
    engine, _, _, _ = _engine(tmp_path, stage_faults={3: StageTimeout("fake", "G0 Z5")})
    assert engine.run().state is RunState.COMPLETED
    engine.writer.close()
    run = _check_frames_match_positions(tmp_path)
    entry = run.journal[1]
    assert entry["attempts"] == 2
    assert "StageTimeout" in entry["failed_attempts"][0]["error"]
    assert [e["attempts"] for e in run.journal] == [1, 2, 1, 1, 1]


@pytest.mark.parametrize("fault", ["timeout", "stale"])
def test_camera_timeout_and_stale_frame_are_retaken(tmp_path, fault):
    engine, _, camera, _ = _engine(tmp_path, camera_faults={2: fault})
    assert engine.run().state is RunState.COMPLETED
    engine.writer.close()
    run = _check_frames_match_positions(tmp_path)
    assert run.journal[2]["attempts"] == 2
    expected = "CameraTimeout" if fault == "timeout" else "StaleFrame"
    assert expected in run.journal[2]["failed_attempts"][0]["error"]
    assert camera.captures == 6


def test_exhausted_retries_stop_the_run_and_keep_finished_frames(tmp_path):
    faults = {6 + k: StageTimeout("fake", "G0") for k in range(3)}  # event 3, 3 tries
    engine, stage, _, _ = _engine(tmp_path, stage_faults=faults, profile=_profile(retries=2))
    final = engine.run()
    engine.writer.close()
    assert final.state is RunState.FAILED and final.reason is FinishReason.STAGE_ERROR
    assert stage.stops == 1
    run = _check_frames_match_positions(tmp_path)
    assert [e["index"] for e in run.journal] == [0, 1, 2]
    assert run.status == "interrupted"


def test_a_disconnect_is_not_retried_and_nothing_moves_after_it(tmp_path):
    engine, stage, _, _ = _engine(
        tmp_path, stage_faults={4: StageDisconnected("fake", "G0", "", "reset")}
    )
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.STAGE_ERROR
    assert len(stage.moves) == 5
    assert [e["index"] for e in open_run(tmp_path / "run").journal] == [0, 1]


def test_a_failing_teardown_step_does_not_hide_the_original_error(tmp_path):
    engine, stage, _, _ = _engine(
        tmp_path, stage_faults={2: StageDisconnected("fake", "G0", "", "gone")}
    )

    def broken_stop():
        raise StageDisconnected("fake", "!", "", "port closed")

    stage.stop = broken_stop
    final = engine.run()
    engine.writer.close()
    assert "gone" in final.message
    assert isinstance(engine.error, StageDisconnected) and "gone" in str(engine.error)
    assert open_run(tmp_path / "run").status == "interrupted"


def test_cancel_is_honoured_at_the_next_event_boundary(tmp_path):
    engine, stage, _, _ = _engine(tmp_path)
    engine.callbacks.append(lambda s: engine.request_cancel() if s.n_done == 2 else None)
    final = engine.run()
    engine.writer.close()
    assert final.state is RunState.CANCELLED
    assert len(stage.moves) == 4 and stage.stops == 1
    assert open_run(tmp_path / "run").status == "cancelled"


def test_pause_waits_at_a_boundary_until_resumed(tmp_path):
    engine, stage, _, _ = _engine(tmp_path)
    paused = threading.Event()

    def observe(status):
        if status.n_done == 1 and status.state is RunState.ACQUIRING and not paused.is_set():
            engine.request_pause()
        if status.state is RunState.PAUSED:
            assert len(stage.moves) == 2
            paused.set()

    engine.callbacks.append(observe)
    threading.Timer(0.05, lambda: paused.wait(5) and engine.request_resume()).start()
    assert engine.run().state is RunState.COMPLETED
    engine.writer.close()
    assert paused.is_set()


def test_sigint_during_a_move_stops_the_stage_and_keeps_finished_frames(tmp_path):
    engine, stage, _, _ = _engine(
        tmp_path, stage_faults={5: lambda: os.kill(os.getpid(), signal.SIGINT)}
    )
    before = signal.getsignal(signal.SIGINT)
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.INTERRUPTED
    assert stage.stops == 1
    assert signal.getsignal(signal.SIGINT) is before
    run = _check_frames_match_positions(tmp_path)
    assert [e["index"] for e in run.journal] == [0, 1]
    assert run.status == "interrupted"


def test_sigint_while_frames_are_written_waits_for_every_frame_handed_over(tmp_path):
    # The writer's thread signals while committing frame 1 and then takes its time, so the
    # interrupt reaches the engine with frames still queued: teardown commits them all before
    # the run record is written.
    engine, _, _, _ = _engine(tmp_path)
    write = engine.writer.write_frame

    def write_then_signal(event, frame, info):
        if event.index == 1:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
        return write(event, frame, info)

    engine.writer.write_frame = write_then_signal
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.INTERRUPTED
    run = _check_frames_match_positions(tmp_path)
    indices = [e["index"] for e in run.journal]
    assert indices == list(range(len(indices))) and len(indices) >= 2
    assert run.record["sessions"][-1]["frames_done"] == len(indices) == final.n_done
    assert run.status == "interrupted"


def test_a_storage_error_in_the_writer_stops_the_run(tmp_path):
    engine, stage, _, _ = _engine(tmp_path)
    write = engine.writer.write_frame

    def fail_on_frame_2(event, frame, info):
        if event.index == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(event, frame, info)

    engine.writer.write_frame = fail_on_frame_2
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.STORAGE_ERROR and "No space left" in final.message
    run = _check_frames_match_positions(tmp_path)
    assert [e["index"] for e in run.journal] == [0, 1] and final.n_done == 2
    # Frames acquired after the failed one (the fake stage is instant) are never journalled.
    assert run.status == "interrupted" and stage.stops == 1


def test_a_resumed_engine_takes_only_the_missing_frames(tmp_path):
    engine, _, _, plan = _engine(tmp_path, stage_faults={4: StageDisconnected("fake", "G0")})
    engine.run()
    engine.writer.close()
    writer, retake = RunWriter.resume(tmp_path / "run", _profile())
    assert retake == []
    stage = FakeStage()
    engine = Engine(stage, FakeCamera(stage), writer, plan.events, session="resume")
    assert engine.run().state is RunState.COMPLETED
    writer.close()
    assert stage.moves == [p for e in plan.events[2:] for p in (e.approach_mm, e.target_mm)]
    run = _check_frames_match_positions(tmp_path)
    assert [e["index"] for e in run.journal] == [0, 1, 2, 3, 4]
    assert [s["kind"] for s in run.record["sessions"]] == ["start", "resume"]


@pytest.mark.parametrize("fault", sorted(BAD_FRAMES))
def test_an_invalid_frame_is_never_stored_and_is_retaken(tmp_path, fault):
    # Capture 2 (frame 2) is invalid; the engine refuses it before the writer sees it and takes
    # the frame again, so every stored frame still shows its stage position.
    engine, _, _, _ = _engine(tmp_path, camera_faults={2: fault})
    final = engine.run()
    engine.writer.close()
    assert final.state is RunState.COMPLETED
    run = _check_frames_match_positions(tmp_path)
    entries = {e["index"]: e for e in run.journal}
    assert entries[2]["attempts"] == 2
    assert "InvalidFrame" in entries[2]["failed_attempts"][0]["error"]


def test_a_camera_that_keeps_sending_invalid_frames_fails_as_a_camera_error(tmp_path):
    faults = {number: "wraps" for number in range(2, 5)}
    engine, stage, _, _ = _engine(tmp_path, camera_faults=faults)
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.CAMERA_ERROR
    assert "do not fit uint16" in final.message and "wrap around" in final.message
    run = _check_frames_match_positions(tmp_path)
    assert [e["index"] for e in run.journal] == [0, 1]
    assert stage.stops == 1


def test_an_oserror_from_the_camera_is_a_camera_error_not_a_storage_error(tmp_path):
    engine, _, _, _ = _engine(tmp_path, camera_faults={1: "oserror"}, profile=_profile(retries=0))
    final = engine.run()
    engine.writer.close()
    assert final.reason is FinishReason.CAMERA_ERROR
    assert "Input/output error" in final.message
    assert [e["index"] for e in open_run(tmp_path / "run").journal] == [0]
    assert open_run(tmp_path / "run").status == "interrupted"


def test_saturated_pixels_are_counted_per_frame_in_the_journal(tmp_path):
    # A 16-bit sensor: 65535 is full scale. Capture 3 (frame 3) has 7 pixels there; the
    # others show their stage position in µm, far below it.
    def bright():
        frame = position_frame(7.0)
        frame.flat[:7] = 65535
        return frame

    BAD_FRAMES["bright"] = bright
    profile = validate_profile(
        _profile().model_dump() | {"sensor": {"shape": list(SHAPE), "bit_depth": 16}}
    )
    engine, _, _, _ = _engine(tmp_path, camera_faults={3: "bright"}, profile=profile)
    try:
        assert engine.run().state is RunState.COMPLETED
    finally:
        engine.writer.close()
        del BAD_FRAMES["bright"]
    run = open_run(tmp_path / "run")
    for entry in run.journal:
        stored = np.asarray(run.frames[entry["index"]])
        assert entry["saturated_px"] == int(np.count_nonzero(stored == 65535))
    assert run.saturated() == {3: 7}
