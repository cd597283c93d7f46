"""The profile's devices together: `open_devices`, the acquisition's default `DeviceOpener`.

`open_devices(profile, home)` is both together, connected and open, as the acquisition engine
needs them, each the device its own block names: the stage of `[stage]` (the emulator for
`port = "sim"`) and the camera of `[camera]`. The simulated rig (`zcam.rig.devices.simulated`)
is the emulated stage with the virtual camera; `port = "sim"` with an OpenCV camera is the
emulated stage with that camera, never the virtual one. A bench stage that needs homing is
refused (`StageNotHomed`, naming `--home`) before the camera opens, unless `home` is set. The
camera opens before the stage homes, and frames of another shape or bit depth than the
profile's `[sensor]` are refused then (`check_camera_frames`), before anything moves. The
virtual camera with an emulator served on a pty by `zcam sim serve` (another process) renders at
the stage's read-back (that emulator has ideal mechanics), so a bench profile can be tried end
to end on it, and so does it at a software-only stage backend's (`simulated`); with a real
stage it is refused (`check_sim_camera`).

It sits above both the factory (rig.devices.factory: each device built from its block) and the
simulated rig (rig.devices.simulated, built from the factory's emulated stage and the virtual
camera), and chooses between them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

from zcam.config.camera import camera_backend
from zcam.config.profile import Profile
from zcam.rig.devices.camera import Camera, check_camera_frames
from zcam.rig.devices.factory import open_camera, open_stage
from zcam.rig.devices.simulated import camera_at_reading, open_sim_rig
from zcam.rig.devices.stage import Stage, check_acquire_reference, check_sim_camera, not_homed


@dataclass
class Devices:
    """A connected stage and an open camera; simulated rigs also write their truth."""

    stage: Stage
    camera: Camera
    write_truth: Callable[[Path], object] | None = None


DeviceOpener = Callable[[Profile, bool], AbstractContextManager[Devices]]
"""(profile, home first) → a context holding the profile's devices, ready to move."""


@contextlib.contextmanager
def open_devices(profile: Profile, home: bool) -> Iterator[Devices]:
    """The profile's stage and camera, each the device its own block names.

    `port = "sim"` with the virtual camera is the simulated rig (`open_sim_rig`: the camera
    renders the emulated carriage, imperfections included); with another camera it is the
    emulated stage and that camera (a bench camera tried on a simulated stage). The virtual
    camera on the pty of `zcam sim serve` renders at the stage's read-back. A simulated
    controller loses its position whenever its port opens (as an Arduino does), so a simulated
    stage is homed whenever its driver says it needs to be; a bench stage only when asked.
    """
    check_sim_camera(profile.camera.kind, profile.stage)
    check_acquire_reference(profile.stage)
    renders_at_stage = camera_backend(profile.camera.kind).renders_at_stage
    if profile.stage.is_sim and renders_at_stage:
        with open_sim_rig(profile) as rig:
            rig.start(home)
            yield Devices(rig.stage, rig.camera, rig.write_truth)
        return
    stage = open_stage(profile)
    camera: Camera | None = None
    write_truth: Callable[[Path], object] | None = None
    try:
        stage.connect()
        homing = home or (stage.needs_homing and profile.stage.is_sim)
        if stage.needs_homing and not homing:
            raise not_homed(stage, profile.stage)
        if renders_at_stage:
            camera, write_truth = camera_at_reading(profile, stage.position)
        else:
            camera = open_camera(profile)
        camera.open()
        check_camera_frames(camera, profile.sensor)
        if homing:
            stage.home()
        yield Devices(stage, camera, write_truth)
    finally:
        if camera is not None:
            with contextlib.suppress(Exception):
                camera.close()
        stage.close()
