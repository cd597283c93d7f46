"""The Basler backend (rig.devices.basler_camera) against pylon's own camera emulator.

pypylon ships the pylon runtime; with `PYLON_CAMEMU=2` it enumerates two "Basler Emulation"
devices (0815-0000, 0815-0001), whose parameters, grab engine, trigger and image files are
pylon's own. What a test checks is what the device was told (its parameters read back through
pylon), what it delivered (pixel for pixel, against files the test wrote or pylon's test
pattern) and what the run on disk holds. The stage, where one is needed, is the GRBL emulator on
a real pty. The end-to-end test acquires the calibration stack and a scene with the emulator as
the camera, its frames rendered by the simulator at the stage's position and delivered through
image files, and compares `zcam calibrate` (and the frames) with the virtual camera's run.

The module needs the `basler` extra (pypylon; `pip install '.[basler]'`, as .ci/run installs)
and is skipped, saying so, where it is absent.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tifffile

os.environ.setdefault("PYLON_CAMEMU", "2")
pylon = pytest.importorskip("pypylon.pylon", reason="the basler extra (pypylon) is not installed")
genicam = pytest.importorskip("pypylon.genicam")

from zcam.config.camera import BaslerCamera  # noqa: E402
from zcam.config.errors import InputError  # noqa: E402
from zcam.config.optics import SensorSettings  # noqa: E402
from zcam.config.profile import Profile, load_profile, validate_profile  # noqa: E402
from zcam.rig import cli  # noqa: E402
from zcam.rig.devices import basler_camera  # noqa: E402
from zcam.rig.devices.basler_camera import (  # noqa: E402
    BaslerCameraDriver,
    select_device,
    write_emulator_image,
)
from zcam.rig.devices.camera import (  # noqa: E402
    Camera,
    Reporting,
    Shutter,
    check_camera_frames,
)
from zcam.rig.devices.factory import open_camera  # noqa: E402
from zcam.rig.devices.opener import Devices  # noqa: E402
from zcam.rig.devices.simulated import SimulatedCamera, open_sim_rig  # noqa: E402
from zcam.rig.errors import CameraError  # noqa: E402
from zcam.rig.storage.runs import open_run  # noqa: E402
from zcam.rig.workflows.acquire import run_acquisition  # noqa: E402
from zcam.sim.emulators import grbl_emulator_settings  # noqa: E402
from zcam.sim.grbl import GrblEmulator  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    "ignore:builtin type .* has no __module__:DeprecationWarning"
)

SHAPE = (48, 64)
SERIAL = "0815-0000"


def camera_for(
    bits: int = 12, shape: tuple[int, int] = SHAPE, **settings: Any
) -> BaslerCameraDriver:
    settings.setdefault("roi_px", (0, 0, shape[1], shape[0]))
    block = BaslerCamera(serial_number=SERIAL, frame_timeout_s=1.0, **settings)
    return BaslerCameraDriver(block, SensorSettings(shape=shape, bit_depth=bits))


def ramp(shape: tuple[int, int], bits: int, offset: int = 0) -> np.ndarray:
    rows, columns = np.indices(shape)
    values = (rows * 97 + columns * 13 + offset) % 2**bits
    return values.astype(np.uint8 if bits == 8 else np.uint16)


# -- choosing the device ---------------------------------------------------------------------


def _info(serial: str, user_name: str = "") -> Any:
    info = pylon.DeviceInfo()
    info.SetSerialNumber(serial)
    info.SetModelName("acA1440-220um")
    info.SetUserDefinedName(user_name)
    return info


def test_the_device_is_chosen_by_serial_number_or_user_name() -> None:
    attached = [_info("40012345", "left"), _info("40012346", "right")]
    by_serial = select_device(BaslerCamera(serial_number="40012346"), attached)
    by_name = select_device(BaslerCamera(user_name="left"), attached)
    assert by_serial.GetSerialNumber() == "40012346"
    assert by_name.GetSerialNumber() == "40012345"


@pytest.mark.parametrize(
    ("settings", "attached", "message"),
    [
        (
            {"serial_number": "40099999"},
            [("40012345", "left")],
            'no camera with serial number 40099999; attached: 40012345 (acA1440-220um, "left")',
        ),
        (
            {"user_name": "rig"},
            [("40012345", "rig"), ("40012346", "rig")],
            '2 cameras match (user name "rig" picks one); attached: 40012345',
        ),
        ({}, [("40012345", ""), ("40012346", "")], "2 cameras match (camera.serial_number or"),
        ({}, [], "no Basler camera attached (check its cable, power and link"),
    ],
)
def test_an_absent_or_ambiguous_device_is_refused_listing_what_is_attached(
    settings: dict[str, str], attached: list[tuple[str, str]], message: str
) -> None:
    with pytest.raises(CameraError) as refused:
        select_device(BaslerCamera(**settings), [_info(*a) for a in attached])
    assert message in str(refused.value)
    assert "\n" not in str(refused.value)


def test_the_emulated_devices_are_found_by_serial_number() -> None:
    with camera_for() as camera:
        assert camera.description["serial_number"] == SERIAL
        assert camera.description["device_class"] == "BaslerCamEmu"
        assert camera.name == f"basler Emulation {SERIAL}"


# -- what the device is told -----------------------------------------------------------------


def test_exposure_in_seconds_is_the_devices_microseconds_and_reads_back() -> None:
    with camera_for(gain_db=6.0, black_level=8.0) as camera:
        assert camera.set_exposure(0.0125) == pytest.approx(0.0125)
        device = camera.device
        assert device.ExposureTime.Value == pytest.approx(12500.0)
        assert device.Gain.Value == pytest.approx(6.0, rel=1e-4)  # the device's own step
        assert device.BlackLevel.Value == pytest.approx(8.0)
        assert device.ExposureAuto.Value == "Off"
        assert device.TriggerMode.Value == "On" and device.TriggerSource.Value == "Software"
        with pytest.raises(InputError, match=r"plan.exposure_s: 20 s is outside .* range"):
            camera.set_exposure(20.0)
        assert camera.exposure() == pytest.approx(0.0125)


@pytest.mark.parametrize(("bits", "dtype", "peak"), [(8, np.uint8, 255), (12, np.uint16, 4080)])
def test_the_pixel_format_keeps_the_sensors_bit_depth(bits: int, dtype: type, peak: int) -> None:
    # pylon's test pattern 1 is a ramp over the full scale of the format: 8 bits, shifted up.
    with camera_for(bits=bits, shape=(64, 1024), roi_px=(0, 0, 1024, 64)) as camera:
        camera.device.TestImageSelector.Value = "Testimage1"
        frame = camera.capture(raw=True)
        assert camera.device.PixelFormat.Value == f"Mono{bits}"
        assert camera.dtype == dtype and camera.bit_depth == bits
    assert frame.dtype == dtype
    assert int(frame.max()) == peak


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_image_files_arrive_with_every_value_at_the_formats_depth(
    tmp_path: Path, bits: int
) -> None:
    picture = ramp(SHAPE, bits)
    image = tmp_path / "frame.tif"
    write_emulator_image(image, picture, bits)
    with camera_for(bits=bits, emulator_images=image) as camera:
        first = camera.capture(raw=True)
        changed = ramp(SHAPE, bits, offset=5)
        write_emulator_image(image, changed, bits)
        second = camera.capture(raw=True)
    np.testing.assert_array_equal(first, picture)
    np.testing.assert_array_equal(second, changed)  # the file as it is when the frame is asked


def test_the_region_of_interest_crops_the_sensor(tmp_path: Path) -> None:
    full = ramp((120, 160), 12)
    image = tmp_path / "sensor.tif"
    write_emulator_image(image, full, 12)
    with camera_for(roi_px=(16, 8, 64, 48), emulator_images=image) as camera:
        frame = camera.capture(raw=True)
        assert (camera.device.OffsetX.Value, camera.device.OffsetY.Value) == (16, 8)
    np.testing.assert_array_equal(frame, full[8:56, 16:80])


def test_binning_sets_the_device_in_binned_pixels_and_the_runs_pitch_follows() -> None:
    profile = validate_profile(
        {
            "sensor": {"pixel_pitch_mm": 0.00345, "shape": [24, 32], "bit_depth": 12},
            "camera": {
                "kind": "basler",
                "serial_number": SERIAL,
                "roi_px": [16, 8, 64, 48],
                "binning": 2,
            },
        }
    )
    with open_camera(profile) as camera:
        device = camera.device  # type: ignore[attr-defined]
        assert (device.BinningHorizontal.Value, device.BinningVertical.Value) == (2, 2)
        assert (device.Width.Value, device.Height.Value) == (32, 24)
        assert (device.OffsetX.Value, device.OffsetY.Value) == (8, 4)
        assert camera.shape == (24, 32)
        assert camera.capture(raw=True).shape == (24, 32)
    assert profile.frame_pixel_pitch_mm == pytest.approx(0.0069)


def test_a_region_of_interest_that_does_not_give_the_sensor_shape_is_refused() -> None:
    with pytest.raises(InputError, match=r"camera.roi_px: gives 24×32 frames .* sensor.shape"):
        validate_profile(
            {
                "sensor": {"shape": [48, 64]},
                "camera": {"kind": "basler", "roi_px": [0, 0, 64, 48], "binning": 2},
            }
        )


def test_a_format_that_would_drop_bits_is_refused_in_the_profile() -> None:
    with pytest.raises(InputError, match=r"camera.pixel_format: Mono8 holds 8 bits but "):
        validate_profile(
            {"sensor": {"bit_depth": 16}, "camera": {"kind": "basler", "pixel_format": "Mono8"}}
        )


def test_image_files_are_refused_for_a_real_device(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The emulator is the only device here; a real camera is told apart by its device class.
    monkeypatch.setattr(basler_camera, "EMULATOR_CLASS", "BaslerUsb")
    with pytest.raises(InputError, match=r"camera.emulator_images: only pylon's camera emulator"):
        camera_for(emulator_images=tmp_path).open()


# -- frames, stale frames, metadata, release -------------------------------------------------


def _folder_of_frames(folder: Path, n: int) -> list[np.ndarray]:
    folder.mkdir()
    frames = [ramp(SHAPE, 12, offset=100 * k) for k in range(n)]
    for k, frame in enumerate(frames):
        write_emulator_image(folder / f"f{k:02d}.tif", frame, 12)
    return frames


def _file_index(frame: np.ndarray, frames: list[np.ndarray]) -> int:
    return next(k for k, candidate in enumerate(frames) if np.array_equal(candidate, frame))


def test_software_trigger_takes_exactly_one_new_frame_per_capture(tmp_path: Path) -> None:
    # A folder: the emulator delivers its files in turn, one per frame it makes.
    frames = _folder_of_frames(tmp_path / "frames", 5)
    taken, block_ids = [], []
    with camera_for(emulator_images=tmp_path / "frames") as camera:
        for _ in range(7):
            taken.append(_file_index(camera.capture(raw=True), frames))
            block_ids.append(camera.frame_metadata[0]["block_id"])
    assert taken == [0, 1, 2, 3, 4, 0, 1]
    assert block_ids == list(range(7))


def test_free_run_keeps_only_a_frame_exposed_after_the_request(tmp_path: Path) -> None:
    frames = _folder_of_frames(tmp_path / "frames", 7)
    with camera_for(emulator_images=tmp_path / "frames", trigger="free_run") as camera:
        records = []
        for _ in range(4):
            frame = camera.capture(raw=True)
            records.append((camera.frame_metadata[0]["block_id"], _file_index(frame, frames)))
    # Every capture drops what was queued and the next two frames: block IDs advance by at
    # least three, and each frame is the file of its own block ID (never an older one).
    block_ids = [block for block, _ in records]
    assert all(later - earlier >= 3 for earlier, later in itertools.pairwise(block_ids))
    assert block_ids[0] >= 2
    assert all(index == block % 7 for block, index in records)


def test_each_frame_carries_the_devices_timestamp_and_block_id() -> None:
    with camera_for() as camera:
        camera.capture(3)
        frames = camera.frame_metadata
        node = camera.device.GetNodeMap().GetNode("DeviceTemperature")
        readable = genicam.IsReadable(node)
    assert [f["block_id"] for f in frames] == [0, 1, 2]
    assert all(isinstance(f["device_timestamp_ticks"], int) for f in frames)
    # A device with DeviceTemperature gives it per frame; the emulator has only its selector.
    assert not readable
    assert all(("temperature_c" in f) == readable for f in frames)


def test_the_camera_is_released_on_every_exit_path(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[Any] = []
    original = pylon.InstantCamera

    def recording(device: Any) -> Any:  # records the real InstantCamera that the driver makes
        made.append(original(device))
        return made[-1]

    monkeypatch.setattr(basler_camera.pylon, "InstantCamera", recording)
    with camera_for() as camera:
        camera.capture(raw=True)
    with contextlib.suppress(RuntimeError), camera_for():
        raise RuntimeError("the caller fails while the camera is open")
    with pytest.raises(InputError, match="does not offer PixelFormat Mono14"):
        camera_for(bits=14).open()
    assert len(made) == 3
    assert not any(instant.IsPylonDeviceAttached() for instant in made)


def test_a_missing_sdk_names_the_extra_to_install() -> None:
    script = (
        "import sys; sys.modules['pypylon'] = None\n"
        "from zcam.config.profile import validate_profile\n"
        "from zcam.rig.devices.factory import open_camera\n"
        "from zcam.rig.errors import CameraError\n"
        "try:\n"
        "    open_camera(validate_profile({'camera': {'kind': 'basler'}}))\n"
        "except CameraError as error:\n"
        "    print(error)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "needs pypylon, which is not installed here: pip install 'zcam[basler]'" in result.stdout


# -- through the engine, on the GRBL emulator ------------------------------------------------

BENCH = """\
[sensor]
pixel_pitch_mm = 0.0768
shape = [{rows}, {columns}]
bit_depth = {bits}

[plan]
gap_near_mm = 5.0
gap_far_mm = 10.0
n_positions = 4
exposure_s = 0.002

[stage]
kind = "grbl"
port = "{port}"
steps_per_mm = 800.0
soft_limits_mm = [4.0, 11.0]
home_direction = "positive"
home_position_mm = 12.0

[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1

[camera]
kind = "basler"
serial_number = "{serial}"
roi_px = [0, 0, {columns}, {rows}]
{extra}
"""


@pytest.fixture
def grbl(tmp_path: Path) -> Iterator[GrblEmulator]:
    (tmp_path / "t.toml").write_text(
        BENCH.format(rows=48, columns=64, bits=12, port="/dev/null", serial=SERIAL, extra=""),
        encoding="utf-8",
    )
    settings = load_profile(tmp_path / "t.toml").stage
    emulator = GrblEmulator(grbl_emulator_settings(settings, time_scale=0.02))
    emulator.start()
    yield emulator
    emulator.stop()


def bench_profile(tmp_path: Path, port: str, bits: int = 12, extra: str = "") -> Path:
    path = tmp_path / "rig.toml"
    text = BENCH.format(rows=48, columns=64, bits=bits, port=port, serial=SERIAL, extra=extra)
    path.write_text(text, encoding="utf-8")
    return path


def test_a_format_the_device_lacks_is_refused_before_anything_moves(
    tmp_path: Path, grbl: GrblEmulator, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = bench_profile(tmp_path, grbl.port, bits=14)
    code = cli.main(["acquire", str(profile), "--out", str(tmp_path / "run"), "--home"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [
        f"zcam: camera.pixel_format: basler Emulation {SERIAL} does not offer PixelFormat "
        "Mono14; it offers Mono8, Mono10, Mono12, Mono16"
    ]
    assert not (tmp_path / "run").exists()
    assert b"$H" not in grbl.received  # the stage was never homed, nor moved
    assert grbl.carriage_span_mm()[0] == grbl.carriage_span_mm()[1]


def test_a_16_bit_run_stores_every_bit_with_each_frames_device_values(
    tmp_path: Path, grbl: GrblEmulator
) -> None:
    # A folder of four 16-bit files, which the emulator delivers in turn, one per position.
    pictures = [ramp(SHAPE, 16, offset=20000 * k) for k in range(4)]
    (tmp_path / "frames").mkdir()
    for k, picture in enumerate(pictures):
        write_emulator_image(tmp_path / "frames" / f"f{k}.tif", picture, 16)
    folder = tmp_path / "frames"
    profile = load_profile(
        bench_profile(tmp_path, grbl.port, bits=16, extra=f'emulator_images = "{folder}"')
    )
    status = run_acquisition(profile, tmp_path / "run", home=True)
    run = open_run(tmp_path / "run")
    frames = run.completed()
    assert status.state.value == "completed"
    assert frames is not None and frames.dtype == np.uint16
    np.testing.assert_array_equal(frames, np.stack(pictures))
    assert int(frames.max()) > 60000  # no bit dropped: 16 bits stored as 16
    lines = run.frame_entries
    assert [len(line["camera_frames"]) for line in lines] == [1, 1, 1, 1]
    assert all("device_timestamp_ticks" in line["camera_frames"][0] for line in lines)
    device = run.record["firmware"]["camera_device"]
    assert (device["serial_number"], device["pixel_format"], device["bit_depth"]) == (
        SERIAL,
        "Mono16",
        16,
    )


def test_a_failed_buffer_is_retried_by_the_engine_and_journalled(
    tmp_path: Path, grbl: GrblEmulator
) -> None:
    profile = load_profile(bench_profile(tmp_path, grbl.port))
    calls = {"n": 0}

    @contextlib.contextmanager
    def devices(profile: Profile, home: bool) -> Iterator[Devices]:
        from zcam.rig.devices.opener import open_devices

        with open_devices(profile, home) as rig:
            camera = rig.camera
            original = camera.capture

            def capture(n_average: int = 1, raw: bool = False) -> np.ndarray:
                calls["n"] += 1
                if calls["n"] == 3:  # the emulator fails the next buffer, as pylon reports it
                    camera.device.ForceFailedBufferCount.Value = 1  # type: ignore[attr-defined]
                    camera.device.ForceFailedBuffer.Execute()  # type: ignore[attr-defined]
                return original(n_average, raw)

            camera.capture = capture  # type: ignore[method-assign]
            yield rig

    status = run_acquisition(profile, tmp_path / "run", home=True, devices=devices)
    run = open_run(tmp_path / "run")
    assert status.state.value == "completed"
    failed = [line for line in run.frame_entries if line["failed_attempts"]]
    assert len(failed) == 1
    assert "InvalidFrame" in failed[0]["failed_attempts"][0]["error"]
    assert "The buffer was incompletely grabbed" in failed[0]["failed_attempts"][0]["error"]


# -- end to end: the calibration stack and a scene through the emulator ----------------------


class RenderedFrames:
    """The Basler camera, fed by the simulator: before each capture the virtual camera renders
    its frame at the stage's true position (as in the virtual camera's own run: same seed, same
    noise, same order), and that frame is written as the emulator's image file, so what the run
    stores is what pylon's emulator delivered at Mono12. The virtual camera's shutter gives the
    dark frames."""

    def __init__(self, virtual: SimulatedCamera, basler: BaslerCameraDriver, image: Path) -> None:
        self.virtual, self.basler, self.image = virtual, basler, image
        self.name = basler.name

    live = True
    shape = property(lambda self: self.basler.shape)
    dtype = property(lambda self: self.basler.dtype)
    frame_counter = property(lambda self: self.basler.frame_counter)
    frame_metadata = property(lambda self: self.basler.frame_metadata)
    description = property(lambda self: self.basler.description)

    def open(self) -> None:
        self.basler.open()

    def close(self) -> None:
        self.basler.close()

    def set_exposure(self, exposure_s: float) -> float:
        self.virtual.set_exposure(exposure_s)
        return self.basler.set_exposure(exposure_s)

    def exposure(self) -> float:
        return self.basler.exposure()

    def set_gain(self, gain: float) -> float:
        return self.basler.set_gain(gain)

    def gain(self) -> float:
        return self.basler.gain()

    def set_shutter(self, closed: bool) -> None:
        self.virtual.set_shutter(closed)

    def discard(self, n_frames: int) -> None:
        self.virtual.discard(n_frames)
        self.basler.discard(n_frames)

    def capture(self, n_average: int = 1, raw: bool = False) -> np.ndarray:
        assert n_average == 1 and raw  # the profiles take single raw frames
        write_emulator_image(self.image, self.virtual.capture(1, raw=True), self.basler.bit_depth)
        return self.basler.capture(1, raw=True)


def _basler_devices(image: Path) -> Any:
    @contextlib.contextmanager
    def devices(profile: Profile, home: bool) -> Iterator[Devices]:
        with open_sim_rig(profile) as rig:
            rig.start(home)
            write_emulator_image(image, np.zeros(rig.camera.shape, np.uint16), 12)
            camera = RenderedFrames(rig.camera, open_camera(profile), image)  # type: ignore[arg-type]
            assert isinstance(camera, Camera) and isinstance(camera, Shutter | Reporting)
            camera.open()
            try:
                yield Devices(rig.stage, camera, rig.write_truth)
            finally:
                camera.close()

    return devices


def _as_basler(profile: Profile, image: Path) -> Profile:
    data = profile.model_dump(mode="json")
    rows, columns = data["sensor"]["shape"]
    data["camera"] = {
        "kind": "basler",
        "serial_number": SERIAL,
        "roi_px": [0, 0, columns, rows],
        "pixel_format": "Mono12",
        "emulator_images": str(image),
    }
    return validate_profile(data)


def _shortened(name: str) -> Profile:
    data = load_profile(name).model_dump(mode="json")
    data["plan"].update(n_positions=24, n_dark=2)
    return validate_profile(data)


def _calibrate(run: Path, out: Path) -> dict[str, Any]:
    code = cli.main(["-q", "calibrate", str(run), "--source-depth-mm", "100", "--out", str(out)])
    assert code == 0
    return json.loads(out.read_text(encoding="utf-8"))


@pytest.mark.slow
def test_end_to_end_the_emulator_gives_the_virtual_cameras_calibration(tmp_path: Path) -> None:
    image = tmp_path / "emulator-frame.tif"
    for name, label in (("sim-point", "cal"), ("sim", "scene")):
        virtual = _shortened(name)
        assert run_acquisition(virtual, tmp_path / f"{label}-virtual").state.value == "completed"
        basler = _as_basler(virtual, image)
        status = run_acquisition(
            basler, tmp_path / f"{label}-basler", devices=_basler_devices(image)
        )
        assert status.state.value == "completed"
    for label in ("cal", "scene"):
        ours, theirs = (
            open_run(tmp_path / f"{label}-basler"),
            open_run(tmp_path / f"{label}-virtual"),
        )
        np.testing.assert_array_equal(ours.completed(), theirs.completed())
        np.testing.assert_array_equal(ours.completed("dark"), theirs.completed("dark"))
        np.testing.assert_array_equal(ours.stage_mm, theirs.stage_mm)
        assert ours.record["firmware"]["camera_device"]["pixel_format"] == "Mono12"
    ours = _calibrate(tmp_path / "cal-basler", tmp_path / "cal-basler.json")
    theirs = _calibrate(tmp_path / "cal-virtual", tmp_path / "cal-virtual.json")
    for mine, virtual in zip(ours["positions"], theirs["positions"], strict=True):
        assert mine["scale"] == pytest.approx(virtual["scale"], rel=1e-6)
        assert mine["drift_px"] == pytest.approx(virtual["drift_px"], rel=1e-6, abs=1e-9)
    assert any(abs(p["scale"] - 1.0) > 1e-4 for p in ours["positions"])  # the stage is imperfect


def test_the_emulators_image_file_format_is_what_pylon_reads(tmp_path: Path) -> None:
    # The writer's convention, read back independently: a 16-bit TIFF at full scale.
    frame = ramp(SHAPE, 12)
    write_emulator_image(tmp_path / "f.tif", frame, 12)
    stored = tifffile.imread(tmp_path / "f.tif")
    np.testing.assert_array_equal(stored, frame.astype(np.uint16) << 4)
    assert not list(tmp_path.glob(".f.tif.*"))  # written whole, then renamed


# -- the bench template ----------------------------------------------------------------------

FILLED = {
    "pixel pitch": "0.00345",
    "gap in mm": "5.0",
    "serial port": '"/dev/ttyUSB0"',
    "steps per mm": "800.0",
    "[min, max]": "[0.5, 12.0]",
    "positive or negative": '"positive"',
    "once homed": "12.5",
    "serial number": f'"{SERIAL}"',
}


def test_the_bench_template_lists_every_value_to_fill_in(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["config", "copy", "bench-basler", str(tmp_path / "rig.toml")]) == 0
    assert cli.main(["config", "check", str(tmp_path / "rig.toml")]) == 2
    missing = set(re.findall(r"rig\.toml: ([a-z_.]+):", capsys.readouterr().err))
    assert missing == {
        "sensor.pixel_pitch_mm",
        "geometry.gap_at_stage_zero_mm",
        "stage.port",
        "stage.steps_per_mm",
        "stage.soft_limits_mm",
        "stage.home_direction",
        "stage.home_position_mm",
        "camera.serial_number",
    }


def test_the_bench_template_filled_in_opens_its_camera(tmp_path: Path) -> None:
    from zcam.config.profile import PROFILE_DIR, parse_profile

    text = (PROFILE_DIR / "bench-basler.toml").read_text(encoding="utf-8")
    filled = re.sub(
        r'"FILL IN:[^"]*"', lambda m: next(v for k, v in FILLED.items() if k in m.group(0)), text
    )
    filled = filled.replace("shape = [1080, 1440]", "shape = [48, 64]").replace(
        "# roi_px = [0, 0, 1440, 1080]", "roi_px = [0, 0, 64, 48]"
    )
    profile = parse_profile(filled, source="rig.toml")
    with open_camera(profile) as camera:
        frame = camera.capture(raw=True)
    assert frame.shape == (48, 64) and frame.dtype == np.uint16
    whole = parse_profile(filled.replace("roi_px = [0, 0, 64, 48]", ""), source="rig.toml")
    with (
        open_camera(whole) as camera,
        pytest.raises(InputError, match=r"delivers 4096×4096 frames but sensor.shape = \[48, 64\]"),
    ):
        check_camera_frames(camera, whole.sensor)  # the emulator's whole sensor, 4096 × 4096
