"""The Micro-Manager backend (rig.devices.micromanager_camera), `zcam plan --useq` and `zcam
import` of a pymmcore-plus MDA's OME-TIFF, on pymmcore-plus's UniMMCore with Python devices.

UniMMCore loads the `.cfg` files written here, whose `#py pyDevice` lines name the Python
camera, Z stage and shutter of tests/mm_devices.py: the whole path through MMCore runs, with no
C++ device adapter installed. The camera's frame k has every pixel at `frame_value(k)`, so what
zcam stores is checked value for value; the MDA is pymmcore-plus's own runner with its
OMETiffWriter, on the sequence `zcam plan --useq` wrote.

The module needs the `micromanager` extra (pymmcore-plus, useq-schema; `pip install
'.[micromanager]'`, as .ci/run installs) and is skipped, saying so, where it is absent.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import tifffile

pytest.importorskip("pymmcore_plus", reason="the micromanager extra (pymmcore-plus) is absent")
useq = pytest.importorskip("useq", reason="the micromanager extra (useq-schema) is absent")

from mm_devices import SHAPE, ZcamTestCamera, frame_value  # noqa: E402

from zcam.config.camera import MicroManagerCamera  # noqa: E402
from zcam.config.errors import InputError  # noqa: E402
from zcam.config.optics import SensorSettings  # noqa: E402
from zcam.config.profile import ProfileError, load_profile, validate_profile  # noqa: E402
from zcam.rig import cli  # noqa: E402
from zcam.rig.devices.camera import check_camera_frames  # noqa: E402
from zcam.rig.devices.factory import open_camera  # noqa: E402
from zcam.rig.devices.micromanager_camera import MicroManagerCameraDriver  # noqa: E402
from zcam.rig.errors import CameraError  # noqa: E402
from zcam.rig.plan import checked_plan  # noqa: E402
from zcam.rig.storage.runs import open_run  # noqa: E402
from zcam.rig.workflows.acquire import run_acquisition  # noqa: E402
from zcam.sim.emulators import grbl_emulator_settings  # noqa: E402
from zcam.sim.grbl import GrblEmulator  # noqa: E402

CAMERA_CFG = """\
#py pyDevice,Camera,mm_devices,ZcamTestCamera
Property,Core,Initialize,1
#py Property,Core,Camera,Camera
"""
TWO_CAMERAS_CFG = """\
#py pyDevice,Left,mm_devices,ZcamTestCamera
#py pyDevice,Right,mm_devices,ZcamTestCamera
Property,Core,Initialize,1
"""
MDA_CFG = """\
#py pyDevice,Camera,mm_devices,ZcamTestCamera
#py pyDevice,Z,mm_devices,ZcamTestStage
#py pyDevice,Shutter,mm_devices,ZcamTestShutter
Property,Core,Initialize,1
#py Property,Core,Camera,Camera
#py Property,Core,Focus,Z
#py Property,Core,Shutter,Shutter
"""


def cfg(tmp_path: Path, text: str, name: str = "rig.cfg") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def camera_for(config: Path, **settings: object) -> MicroManagerCameraDriver:
    block = MicroManagerCamera(config_file=config, frame_timeout_s=1.0, **settings)
    return MicroManagerCameraDriver(block, SensorSettings(shape=SHAPE, bit_depth=16))


def test_the_configurations_camera_delivers_its_frames_and_mmcores_tags(tmp_path: Path) -> None:
    with camera_for(cfg(tmp_path, CAMERA_CFG)) as camera:
        first = camera.capture(raw=True)
        tags = camera.frame_metadata
        mean = camera.capture(2)
        description = camera.description
        assert (camera.shape, camera.dtype, camera.bit_depth) == (SHAPE, np.uint16, 16)
    assert np.all(first == frame_value(1))
    assert np.all(mean == (frame_value(2) + frame_value(3)) / 2)
    assert tags[0]["ZcamFrame"] == "1" and tags[0]["Camera"] == "Camera"
    assert {"ImageNumber", "ElapsedTime-ms", "Binning"} <= set(tags[0])
    assert description["library"] == "mm_devices" and description["roi_px"] == [0, 0, 64, 48]


def test_exposure_in_seconds_is_mmcores_milliseconds(tmp_path: Path) -> None:
    with camera_for(cfg(tmp_path, CAMERA_CFG)) as camera:
        assert camera.exposure() == pytest.approx(0.010)  # as the configuration leaves it
        assert camera.set_exposure(0.025) == pytest.approx(0.025)
        assert ZcamTestCamera.latest is not None
        assert ZcamTestCamera.latest.get_exposure() == pytest.approx(25.0)


def test_the_camera_is_chosen_by_its_device_label(tmp_path: Path) -> None:
    config = cfg(tmp_path, TWO_CAMERAS_CFG)
    with camera_for(config, device="Right") as camera:
        assert camera.name == "micromanager Right"
        camera.capture(raw=True)
    with pytest.raises(
        InputError,
        match=r"camera.device: rig.cfg has no camera 'Middle'; its "
        r"cameras: Left, Right",
    ):
        camera_for(config, device="Middle").open()
    with pytest.raises(InputError, match=r"has no Core-Camera set; its cameras: Left, Right"):
        camera_for(config).open()


def test_a_binning_the_profile_does_not_expect_is_refused(tmp_path: Path) -> None:
    config = cfg(tmp_path, CAMERA_CFG + "#py Property,Camera,Binning,2\n")
    with pytest.raises(
        InputError,
        match=r"camera.binning: 1, but rig.cfg leaves camera "
        r"'Camera' binning 2 \(set camera.binning = 2\)",
    ):
        camera_for(config).open()
    with camera_for(config, binning=2) as camera:
        camera.capture(raw=True)
    profile = validate_profile(
        {
            "sensor": {"pixel_pitch_mm": 0.0065},
            "camera": {"kind": "micromanager", "config_file": str(config), "binning": 2},
        }
    )
    assert profile.frame_pixel_pitch_mm == pytest.approx(0.013)


def test_a_configuration_that_does_not_load_is_one_line_naming_it(tmp_path: Path) -> None:
    config = cfg(tmp_path, "#py pyDevice,Camera,no_such_module_here,Camera\n", "broken.cfg")
    with pytest.raises(CameraError) as refused:
        camera_for(config).open()
    message = str(refused.value)
    assert "broken.cfg" in message and "no_such_module_here" in message and "\n" not in message


def test_a_missing_configuration_file_is_a_profile_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = tmp_path / "rig.toml"
    profile.write_text('[camera]\nkind = "micromanager"\nconfig_file = "nowhere.cfg"\n')
    assert cli.main(["config", "check", str(profile)]) == 2
    assert (
        f"camera.config_file: {tmp_path / 'nowhere.cfg'}: no such file" in capsys.readouterr().err
    )
    with pytest.raises(ProfileError, match=r"camera.config_file: missing"):
        validate_profile({"camera": {"kind": "micromanager"}})


# -- through the engine, on the GRBL emulator ------------------------------------------------

BENCH = """\
[sensor]
pixel_pitch_mm = 0.0065
shape = [48, 64]
bit_depth = 16

[plan]
gap_near_mm = 5.0
gap_far_mm = 10.0
n_positions = 5
exposure_s = 0.004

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
kind = "micromanager"
config_file = "{config}"
"""


@pytest.fixture
def grbl(tmp_path: Path) -> Iterator[GrblEmulator]:
    (tmp_path / "t.toml").write_text(
        BENCH.format(port="/dev/null", config=cfg(tmp_path, CAMERA_CFG, "t.cfg")), encoding="utf-8"
    )
    emulator = GrblEmulator(
        grbl_emulator_settings(load_profile(tmp_path / "t.toml").stage, time_scale=0.02)
    )
    emulator.start()
    yield emulator
    emulator.stop()


def test_an_acquisition_stores_the_cameras_frames_with_mmcores_tags(
    tmp_path: Path, grbl: GrblEmulator
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(BENCH.format(port=grbl.port, config=cfg(tmp_path, CAMERA_CFG)))
    status = run_acquisition(load_profile(path), tmp_path / "run", home=True)
    run = open_run(tmp_path / "run")
    assert status.state.value == "completed"
    frames = run.completed()
    assert frames is not None and frames.dtype == np.uint16
    taken = [int(line["camera_frames"][0]["ZcamFrame"]) for line in run.frame_entries]
    assert taken == sorted(taken) and len(set(taken)) == 5
    for line, frame in zip(run.frame_entries, frames[np.argsort(run.indices)], strict=True):
        assert np.all(frame == frame_value(int(line["camera_frames"][0]["ZcamFrame"])))
    assert run.record["firmware"]["camera_device"]["library"] == "mm_devices"


# -- zcam plan --useq, a pymmcore-plus MDA, zcam import --------------------------------------


def test_the_plan_as_an_mdasequence_is_uniform_in_inverse_gap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["plan", "sim-point", "--useq", str(tmp_path / "plan.json"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    sequence = useq.MDASequence.model_validate_json((tmp_path / "plan.json").read_text())
    profile = load_profile("sim-point")
    frames = checked_plan(profile).frames
    z_um = [event.z_pos for event in sequence]
    assert summary["useq"] == str(tmp_path / "plan.json")
    assert z_um == pytest.approx([1000.0 * e.target_mm for e in frames])
    assert sequence.setup.exposure == pytest.approx(1000.0 * profile.plan.exposure_s)
    zcam = sequence.metadata["zcam"]
    # Uniform in 1/gap, each position rounded to the stage's whole steps (1/800 mm).
    inverse = np.linspace(1 / profile.plan.gap_far_mm, 1 / profile.plan.gap_near_mm, len(z_um))
    ideal_mm = np.sort(1.0 / inverse)
    assert np.abs(np.sort(zcam["gap_mm"]) - ideal_mm).max() <= 0.5 / 800 + 1e-12
    assert len(z_um) == profile.plan.n_positions and zcam["n_dark"] == profile.plan.n_dark


def test_useq_output_needs_a_folder_that_exists(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["plan", "sim", "--useq", "/nonexistent-folder/plan.json"]) == 2
    assert "--useq: /nonexistent-folder/plan.json: folder /nonexistent-folder does not exist" in (
        capsys.readouterr().err
    )


@pytest.fixture
def mda_run(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A pymmcore-plus MDA of `zcam plan --useq`'s sequence, saved by its OMETiffWriter:
    (the OME-TIFF, the sequence, a profile for the import)."""
    from pymmcore_plus.experimental.unicore import UniMMCore

    from zcam.rig.devices.micromanager_camera import quiet_discovery

    profile = tmp_path / "rig.toml"
    profile.write_text(
        BENCH.format(port="/dev/null", config=cfg(tmp_path, MDA_CFG, "mda.cfg"))
        .replace("n_positions = 5", "n_positions = 6")
        .replace("[camera]", '[mask]\nkind = "mseq"\norder = 6\npitch_mm = 0.05\n\n[camera]'),
        encoding="utf-8",
    )
    plan = tmp_path / "plan.json"
    assert cli.main(["plan", str(profile), "--useq", str(plan)]) == 0
    with quiet_discovery():
        core = UniMMCore()
    core.loadSystemConfiguration(str(tmp_path / "mda.cfg"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # its handlers move to ome-writers
        from pymmcore_plus.mda.handlers import OMETiffWriter

    stack = tmp_path / "stack.ome.tif"
    core.mda.run(
        useq.MDASequence.model_validate_json(plan.read_text()), output=OMETiffWriter(stack)
    )
    core.unloadAllDevices()
    return stack, plan, profile


def test_a_pymmcore_plus_ome_tiff_is_imported_with_its_sequences_z_positions(
    tmp_path: Path, mda_run: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    stack, plan, profile = mda_run
    with tifffile.TiffFile(stack) as tif:
        assert tif.is_ome and "PositionZ" not in (tif.ome_metadata or "")  # it records none
    code = cli.main(
        [
            "import",
            str(stack),
            "--out",
            str(tmp_path / "run"),
            "--useq",
            str(plan),
            "--profile",
            str(profile),
        ]
    )
    assert code == 0, capsys.readouterr().err
    run = open_run(tmp_path / "run")
    expected = checked_plan(load_profile(profile)).frames
    by_index = sorted(expected, key=lambda e: e.index)
    np.testing.assert_allclose(run.stage_mm, [e.target_mm for e in by_index], rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.gaps_mm, [e.gap_mm for e in by_index], rtol=1e-12)
    frames = run.completed()
    assert frames is not None
    # The MDA took its frames in plan order; frame k of the stack is the camera's (k + 1)th.
    visit = [e.index for e in expected]
    for k, index in enumerate(visit):
        assert np.all(frames[index] == frame_value(k + 1))
    assert run.record["imported"]["gaps_from"].startswith(f"--useq {plan}")
    assert [line["exposure_s"] for line in run.frame_entries] == pytest.approx([0.004] * 6)


def test_without_the_sequence_the_import_says_where_the_positions_are(
    tmp_path: Path, mda_run: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    stack, _, profile = mda_run
    code = cli.main(
        ["import", str(stack), "--out", str(tmp_path / "run"), "--profile", str(profile)]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "give --gaps-mm FILE, or --useq FILE (the MDASequence that took it)" in err
    assert not (tmp_path / "run").exists()


def test_a_sequence_of_another_size_is_refused(
    tmp_path: Path, mda_run: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    stack, plan, profile = mda_run
    data = json.loads(plan.read_text())
    data["z_plan"]["absolute"] = data["z_plan"]["absolute"][:-1]
    (tmp_path / "short.json").write_text(json.dumps(data))
    code = cli.main(
        [
            "import",
            str(stack),
            "--out",
            str(tmp_path / "run"),
            "--useq",
            str(tmp_path / "short.json"),
            "--profile",
            str(profile),
        ]
    )
    assert code == 2
    assert "expected 6 events with a z position, one per plane of the source, got 5" in (
        capsys.readouterr().err
    )


def test_open_camera_makes_the_micromanager_driver(tmp_path: Path) -> None:
    profile = validate_profile(
        {"camera": {"kind": "micromanager", "config_file": str(cfg(tmp_path, CAMERA_CFG))}}
    )
    assert isinstance(open_camera(profile), MicroManagerCameraDriver)


def test_a_frame_that_is_not_the_sensors_shape_is_refused(tmp_path: Path) -> None:
    sensor = SensorSettings(shape=(50, 64), bit_depth=16)
    block = MicroManagerCamera(config_file=cfg(tmp_path, CAMERA_CFG))
    with (
        MicroManagerCameraDriver(block, sensor) as camera,
        pytest.raises(InputError, match=r"delivers 48×64 frames but sensor.shape = \[50, 64\]"),
    ):
        check_camera_frames(camera, sensor)


def test_the_bench_template_lists_every_value_to_fill_in(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["config", "copy", "bench-micromanager", str(tmp_path / "rig.toml")]) == 0
    assert cli.main(["config", "check", str(tmp_path / "rig.toml")]) == 2
    err = capsys.readouterr().err
    assert "rig.toml: camera.config_file: fill in this bench value" in err
    text = (tmp_path / "rig.toml").read_text(encoding="utf-8")
    filled = text.replace(
        '"FILL IN: path to your Micro-Manager .cfg"', f'"{cfg(tmp_path, CAMERA_CFG)}"'
    )
    filled = filled.replace("shape = [1080, 1440]", "shape = [48, 64]").replace(
        "bit_depth = 12", "bit_depth = 16"
    )
    (tmp_path / "rig.toml").write_text(filled, encoding="utf-8")
    assert cli.main(["config", "check", str(tmp_path / "rig.toml")]) == 2
    assert "camera" not in capsys.readouterr().err  # what is left to fill in is the stage's
