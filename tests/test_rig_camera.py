"""The OpenCV camera backend against real OpenCV sources that the tests write to disk.

The image-sequence backend (`frame_%03d.png`) and a video file stand in for a camera; each
frame's content is known, so what the backend delivers is checked pixel for pixel. Only the
wedged driver of the watchdog test is mocked (it says so).
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from zcam.config.camera import OpenCVCamera
from zcam.rig.devices.camera import Camera
from zcam.rig.devices.opencv_camera import (
    OpenCVCameraDriver,
    exposure_from_device,
    exposure_to_device,
)
from zcam.rig.errors import CameraError, CameraTimeout

SHAPE = (12, 20)
N_FRAMES = 6


def _frame16(index: int) -> np.ndarray:
    rows, columns = np.indices(SHAPE)
    return (rows * 1000 + columns * 10 + index + 40000).astype(np.uint16)


@pytest.fixture(scope="module")
def gray16_pattern(tmp_path_factory: pytest.TempPathFactory) -> str:
    folder = tmp_path_factory.mktemp("gray16")
    for i in range(N_FRAMES):
        assert cv2.imwrite(str(folder / f"frame_{i:03d}.png"), _frame16(i))
    return str(folder / "frame_%03d.png")


def _camera(source: str, **overrides: object) -> OpenCVCameraDriver:
    settings = OpenCVCamera(source=source, backend="images", frame_timeout_s=0.2, **overrides)
    return OpenCVCameraDriver(settings)


def test_raw_frames_keep_their_16_bit_values_in_order(gray16_pattern: str) -> None:
    with _camera(gray16_pattern) as camera:
        assert isinstance(camera, Camera)
        assert camera.shape == SHAPE
        assert camera.dtype == np.uint16
        first = camera.capture(raw=True)
        second = camera.capture(raw=True)
    assert first.dtype == np.uint16
    np.testing.assert_array_equal(first, _frame16(0))
    np.testing.assert_array_equal(second, _frame16(1))


def test_discard_drops_buffered_frames_and_averages_are_float32_means(gray16_pattern: str) -> None:
    with _camera(gray16_pattern) as camera:
        camera.discard(2)
        counter = camera.frame_counter
        mean = camera.capture(n_average=3)
        advanced = camera.frame_counter - counter
    expected = (_frame16(2).astype(np.float64) + _frame16(3) + _frame16(4)) / 3
    assert mean.dtype == np.float32
    np.testing.assert_allclose(mean, expected, rtol=1e-7)
    assert advanced == 3


def test_end_of_the_sequence_is_a_camera_timeout(gray16_pattern: str) -> None:
    with _camera(gray16_pattern) as camera:
        camera.discard(N_FRAMES)
        with pytest.raises(CameraTimeout, match=r"no frame within 0.2 s"):
            camera.capture(raw=True)


def test_colour_frames_become_gray_luma(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, size=(*SHAPE, 3), dtype=np.uint8)
    assert cv2.imwrite(str(tmp_path / "c_000.png"), bgr)
    with _camera(str(tmp_path / "c_%03d.png")) as camera:
        gray = camera.capture(raw=True)
    blue, green, red = (bgr[..., k].astype(np.float64) for k in range(3))
    luma = 0.299 * red + 0.587 * green + 0.114 * blue
    assert gray.dtype == np.uint8
    assert np.max(np.abs(gray - luma)) <= 0.5 + 1e-9


def test_video_file_frames_in_order(tmp_path: Path) -> None:
    path = tmp_path / "stack.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, SHAPE[::-1], False)
    levels = [30, 90, 150, 210]
    for level in levels:
        writer.write(np.full(SHAPE, level, np.uint8))
    writer.release()
    settings = OpenCVCamera(source=str(path), backend="ffmpeg", frame_timeout_s=0.2)
    with OpenCVCameraDriver(settings) as camera:
        means = [float(camera.capture(raw=True).mean()) for _ in levels]
    np.testing.assert_allclose(means, levels, atol=3.0)


def test_ignored_exposure_is_logged_and_kept_as_nominal(
    gray16_pattern: str, caplog: pytest.LogCaptureFixture
) -> None:
    with _camera(gray16_pattern) as camera, caplog.at_level(logging.WARNING):
        assert math.isnan(camera.exposure())
        assert camera.set_exposure(0.005) == 0.005
        assert camera.exposure() == 0.005
    assert any("ignored exposure" in r.getMessage() for r in caplog.records)


def test_exposure_units_round_trip() -> None:
    for unit, device_value in (("seconds", 0.005), ("v4l2_100us", 50.0), ("log2_s", -7.0)):
        exposure_s = 0.005 if unit != "log2_s" else 2.0**-7
        assert exposure_to_device(exposure_s, unit) == pytest.approx(device_value)
        assert exposure_from_device(device_value, unit) == pytest.approx(exposure_s)


def test_missing_source_is_a_camera_error(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match=r"cannot open source"):
        _camera(str(tmp_path / "none_%03d.png")).open()


def test_placeholder_source_is_refused() -> None:
    with pytest.raises(ValueError, match=r"fill in the camera"):
        OpenCVCamera(source="FILL IN: camera index or path")


def test_a_16_bit_pattern_keeps_its_depth_with_backend_any(gray16_pattern: str) -> None:
    # OpenCV's own choice for `any` is FFmpeg, which turns 16-bit PNGs into uint8.
    settings = OpenCVCamera(source=gray16_pattern, backend="any", frame_timeout_s=0.2)
    with OpenCVCameraDriver(settings) as camera:
        assert camera.dtype == np.uint16
        frames = [camera.capture(raw=True) for _ in range(2)]
    np.testing.assert_array_equal(frames[0], _frame16(0))
    np.testing.assert_array_equal(frames[1], _frame16(1))


def test_opencv_warnings_do_not_reach_stderr(tmp_path: Path) -> None:
    # A real process: OpenCV writes its `[ WARN:0@…]` lines to file descriptor 2 itself.
    import subprocess
    import sys

    script = (
        "from zcam.config.camera import OpenCVCamera\n"
        "from zcam.rig.devices.opencv_camera import OpenCVCameraDriver\n"
        "from zcam.rig.errors import CameraError\n"
        "import cv2\n"
        f"cv2.VideoCapture({str(tmp_path / 'x.avi')!r}, cv2.CAP_FFMPEG)\n"
        f"source = {str(tmp_path / 'none_%03d.png')!r}\n"
        "try:\n"
        "    OpenCVCameraDriver(OpenCVCamera(source=source, backend='ffmpeg')).open()\n"
        "except CameraError as error:\n"
        "    print(error)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "cannot open source" in result.stdout
    assert "WARN" not in result.stderr, result.stderr


class BlockingCapture:
    """Mocked: a `cv2.VideoCapture` whose `read()` blocks until released, as a wedged USB
    camera's driver does; such a device cannot be produced without the hardware. The first
    read (on `open`) returns at once."""

    def __init__(self, *args: object) -> None:
        self.release_read = __import__("threading").Event()
        self.reads = 0

    def isOpened(self) -> bool:
        return True

    def read(self) -> tuple[bool, np.ndarray]:
        self.reads += 1
        if self.reads > 1:
            self.release_read.wait()
        return True, _frame16(self.reads)

    def set(self, prop: int, value: float) -> bool:
        return False

    def get(self, prop: int) -> float:
        return -1.0

    def release(self) -> None:
        pass


def test_the_frame_timeout_holds_when_the_driver_read_never_returns(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    captures: list[BlockingCapture] = []

    def make(*args: object) -> BlockingCapture:
        captures.append(BlockingCapture())
        return captures[-1]

    monkeypatch.setattr(cv2, "VideoCapture", make)
    settings = OpenCVCamera(source=0, backend="v4l2", frame_timeout_s=0.2)
    camera = OpenCVCameraDriver(settings)
    camera.open()
    camera.capture(raw=True)  # the frame read on open
    outcome: list[BaseException] = []

    def capture() -> None:
        try:
            camera.capture(raw=True)
        except CameraTimeout as error:
            outcome.append(error)

    worker = threading.Thread(target=capture)
    worker.start()
    worker.join(timeout=20)
    assert not worker.is_alive(), "capture() hung with the driver's read()"
    assert len(outcome) == 1 and "did not return" in str(outcome[0])
    # The wedged read comes back late: its frame (read 2) was taken at an unknown moment and
    # is dropped; the next capture delivers a frame read after it was asked for.
    captures[0].release_read.set()
    np.testing.assert_array_equal(camera.capture(raw=True), _frame16(3))
    camera.close()


def test_a_recorded_source_is_not_live_and_a_device_is(gray16_pattern: str, tmp_path: Path) -> None:
    video = tmp_path / "stack.avi"
    video.write_bytes(b"")
    assert not OpenCVCameraDriver(OpenCVCamera(source=gray16_pattern, backend="images")).live
    assert not OpenCVCameraDriver(OpenCVCamera(source=str(video), backend="ffmpeg")).live
    assert OpenCVCameraDriver(OpenCVCamera(source=0)).live
    assert OpenCVCameraDriver(OpenCVCamera(source="/dev/video0", backend="v4l2")).live
    assert OpenCVCameraDriver(OpenCVCamera(source="rtsp://camera/stream")).live


@pytest.mark.parametrize("discard_frames", [0, 2])
def test_an_image_sequence_on_the_simulated_stage_stores_file_k_as_the_kth_frame(
    tmp_path: Path, discard_frames: int
) -> None:
    """Issue 24 items 3 and 5: with `port = "sim"` the profile's OpenCV camera takes the frames
    (not the virtual camera), and no file is lost to the stale-frame flush."""
    import json

    from zcam.config.profile import validate_profile
    from zcam.rig.engine import RunState
    from zcam.rig.storage.runs import open_run
    from zcam.rig.workflows.acquire import run_acquisition

    n_dark, n_positions = 1, 5
    for k in range(n_dark + n_positions + 3):
        assert cv2.imwrite(str(tmp_path / f"png_{k:03d}.png"), _frame16(k))
    pattern = str(tmp_path / "png_%03d.png")
    profile = validate_profile(
        {
            "sensor": {"shape": list(SHAPE), "bit_depth": 16},
            "plan": {"n_positions": n_positions, "n_dark": n_dark, "settle_s": 0.0},
            "stage": {"kind": "grbl", "port": "sim", "soft_limits_mm": [4.0, 11.0]},
            "camera": {
                "kind": "opencv",
                "source": pattern,
                "backend": "images",
                "discard_frames": discard_frames,
            },
            "sim": {"time_scale": 0.05},
        }
    )
    status = run_acquisition(profile, tmp_path / "run")
    assert status.state is RunState.COMPLETED, status.message
    run = open_run(tmp_path / "run")
    np.testing.assert_array_equal(run.completed("dark")[0], _frame16(0))
    for k, frame in enumerate(run.completed()):
        np.testing.assert_array_equal(frame, _frame16(n_dark + k))
    assert all(entry["attempts"] == 1 for entry in run.journal)
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert {session["firmware"]["camera"] for session in record["sessions"]} == {
        f"opencv:{pattern}"
    }
    assert record["profile"]["camera"]["kind"] == "opencv"
    assert not (tmp_path / "run" / "truth.json").exists()


@pytest.mark.parametrize(
    ("sensor", "message"),
    [
        (
            {"shape": [114, 171], "bit_depth": 16},
            "delivers 12×20 frames but sensor.shape = [114, 171]",
        ),
        (
            {"shape": list(SHAPE), "bit_depth": 8},
            "delivers uint16 frames (16 bits) but sensor.bit_depth = 8",
        ),
    ],
)
def test_frames_unlike_the_profiles_sensor_are_refused_before_the_stage_moves(
    gray16_pattern: str, tmp_path: Path, mocker, sensor: dict, message: str
) -> None:
    from zcam.config.errors import InputError
    from zcam.config.profile import validate_profile
    from zcam.rig.devices.factory import EmulatedStage
    from zcam.rig.workflows.acquire import run_acquisition

    profile = validate_profile(
        {
            "sensor": sensor,
            "plan": {"n_positions": 3},
            "stage": {"kind": "grbl", "port": "sim", "soft_limits_mm": [4.0, 11.0]},
            "camera": {"kind": "opencv", "source": gray16_pattern, "backend": "images"},
        }
    )
    homing = mocker.spy(EmulatedStage, "home")
    moves = mocker.spy(EmulatedStage, "move_to")
    with pytest.raises(InputError, match=re.escape(f"camera opencv:{gray16_pattern}: {message}")):
        run_acquisition(profile, tmp_path / "run")
    assert homing.call_count == 0 and moves.call_count == 0
    assert list(tmp_path.iterdir()) == []
