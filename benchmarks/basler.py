"""The Basler backend on pylon's camera emulator at 1024 × 1040 Mono12 (issue 26, "Benchmark").

Measured in one run, on the same emulated device (`PYLON_CAMEMU=1`, its test pattern, the
acquisition frame rate raised to the emulator's maximum):

- emulator free run: frames per second that pylon's own grab loop receives (StartGrabbing,
  RetrieveResult, nothing else): the bound every figure below is compared with;
- zcam software trigger / free run: frames per second of `capture(raw=True)` through the
  driver and the base class's checks (a free-run capture keeps the third frame after the
  request, so its bound is a third of the emulator's rate);
- engine per position: an acquisition through `run_acquisition` (the GRBL emulator on a pty,
  its motion sped up 1000×, so the stage costs little), from the first event to the last
  journal line, divided by the frames; with the time inside the camera's captures, and the
  rest (stage, frame checks, the writer's chunk and journal, fsync'd).

Figures grow on a loaded machine: the load average is printed before and after.

    .venv/bin/python benchmarks/basler.py [--frames 200] [--positions 32] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYLON_CAMEMU", "1")

from printing import print_figures
from pypylon import pylon

from zcam.config.profile import load_profile, parse_profile
from zcam.rig.devices.opener import open_devices
from zcam.rig.engine import RunState
from zcam.rig.workflows.acquire import run_acquisition
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator

ROWS, COLUMNS = 1040, 1024
PROFILE = """\
[sensor]
pixel_pitch_mm = 0.0048
shape = [{rows}, {columns}]
bit_depth = 12

[plan]
gap_near_mm = 5.0
gap_far_mm = 10.0
n_positions = {positions}
exposure_s = 0.001

[stage]
kind = "grbl"
port = "{port}"
steps_per_mm = 800.0
soft_limits_mm = [4.0, 11.0]
home_direction = "positive"
home_position_mm = 12.0
max_speed_mm_s = 50.0
accel_mm_s2 = 2000.0

[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1

[camera]
kind = "basler"
roi_px = [0, 0, {columns}, {rows}]
trigger = "{trigger}"
"""


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def _fastest(camera: pylon.InstantCamera) -> None:
    camera.AcquisitionFrameRateEnable.Value = True
    camera.AcquisitionFrameRate.Value = camera.AcquisitionFrameRate.Max


def emulator_rate(frames: int) -> float:
    """Frames per second pylon's grab loop receives from the emulator in free run."""
    camera = pylon.InstantCamera(pylon.TlFactory.GetInstance().CreateFirstDevice())
    camera.Open()
    try:
        camera.Width.Value, camera.Height.Value = COLUMNS, ROWS
        camera.PixelFormat.Value = "Mono12"
        camera.TriggerMode.Value = "Off"
        _fastest(camera)
        camera.StartGrabbing(pylon.GrabStrategy_OneByOne)
        camera.RetrieveResult(5000, pylon.TimeoutHandling_ThrowException).Release()
        start = time.perf_counter()
        for _ in range(frames):
            camera.RetrieveResult(5000, pylon.TimeoutHandling_ThrowException).Release()
        return frames / (time.perf_counter() - start)
    finally:
        camera.StopGrabbing()
        camera.Close()


def profile_text(port: str, trigger: str, positions: int) -> str:
    return PROFILE.format(
        rows=ROWS, columns=COLUMNS, port=port, trigger=trigger, positions=positions
    )


def driver_rate(trigger: str, frames: int) -> float:
    """Frames per second of zcam's `capture(raw=True)` on the emulator."""
    from zcam.rig.devices.factory import open_camera

    camera = open_camera(parse_profile(profile_text("/dev/null", trigger, 4)))
    with camera:
        _fastest(camera.device)  # type: ignore[attr-defined]
        camera.capture(raw=True)
        start = time.perf_counter()
        for _ in range(frames):
            camera.capture(raw=True)
        return frames / (time.perf_counter() - start)


def engine_per_position(positions: int, folder: Path) -> dict[str, float]:
    """Seconds per position of an acquisition, and the part spent in the camera's captures."""
    (folder / "stage.toml").write_text(profile_text("/dev/null", "software", positions))
    stage = load_profile(folder / "stage.toml").stage
    emulator = GrblEmulator(grbl_emulator_settings(stage, time_scale=0.001))
    emulator.start()
    capture_s = [0.0]
    marks: dict[RunState, float] = {}

    @contextlib.contextmanager
    def devices(profile, home):
        with open_devices(profile, home) as rig:
            _fastest(rig.camera.device)
            capture = rig.camera.capture

            def timed(n_average=1, raw=False):
                start = time.perf_counter()
                try:
                    return capture(n_average, raw)
                finally:
                    capture_s[0] += time.perf_counter() - start

            rig.camera.capture = timed
            yield rig

    try:
        (folder / "rig.toml").write_text(profile_text(emulator.port, "software", positions))
        status = run_acquisition(
            load_profile(folder / "rig.toml"),
            folder / "run",
            home=True,
            devices=devices,
            callbacks=(lambda s: marks.setdefault(s.state, time.perf_counter()),),
        )
    finally:
        emulator.stop()
    if status.state is not RunState.COMPLETED:
        raise SystemExit(f"run did not complete: {status.message}")
    total_s = marks[RunState.FINISHING] - marks[RunState.ACQUIRING]
    return {"total_s": total_s / positions, "capture_s": capture_s[0] / positions}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--positions", type=int, default=32)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    before = _load()
    emulator_fps = emulator_rate(args.frames)
    software_fps = driver_rate("software", args.frames)
    free_fps = driver_rate("free_run", args.frames // 3)
    with tempfile.TemporaryDirectory() as folder:
        engine = engine_per_position(args.positions, Path(folder))
    period_s = 1.0 / emulator_fps
    print_figures(
        {
            "frame": f"{ROWS}x{COLUMNS} Mono12 (uint16)",
            "load average before": before,
            "emulator free run fps": emulator_fps,
            "zcam software trigger fps": software_fps,
            "  / emulator": software_fps / emulator_fps,
            "zcam free run fps": free_fps,
            "  / (emulator / 3)": free_fps / (emulator_fps / 3),
            "engine per position ms": engine["total_s"] * 1e3,
            "  in the camera ms": engine["capture_s"] * 1e3,
            "  the rest ms": (engine["total_s"] - engine["capture_s"]) * 1e3,
            "  / emulator frame period": engine["total_s"] / period_s,
            "load average after": _load(),
        },
        args.json,
    )


if __name__ == "__main__":
    main()
