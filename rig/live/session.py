"""Everything one `zcam live` holds, and what the page may ask of it.

A session opens the profile's devices as the other commands do: the simulated rig when
`stage.port = "sim"` (the emulator in this process, the virtual camera at its carriage), else
the stage through its owner (rig.live.stage) and the profile's camera, the virtual camera
rendering at the stage's last reading when the port is the pty of `zcam sim serve`. The camera
runs as a frame source until the page follows a run: the camera is then closed, so that the
`zcam acquire` writing the run can open it, and the follower is the frame source until the page
goes back to the live view.

`snapshot()` is the state the page shows (the profile's limits and ranges, the stage, the
camera, the run followed); every change to it is announced to the pages
(`FrameFeed.state_changed`), which fetch it again over their WebSocket.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Any

from zcam.config.base import MAX_SECONDS
from zcam.config.camera import camera_backend
from zcam.config.errors import InputError
from zcam.config.profile import Profile
from zcam.rig.devices.camera import Camera
from zcam.rig.devices.factory import open_camera
from zcam.rig.devices.ownership import is_owned_port
from zcam.rig.devices.stage import check_sim_camera
from zcam.rig.errors import CameraError
from zcam.rig.live.camera import CameraSource
from zcam.rig.live.feed import FrameFeed, Sensor
from zcam.rig.live.follow import RunFollower
from zcam.rig.live.stage import Refused, StageLink

log = logging.getLogger(__name__)


class LiveSession:
    """The devices, the frame sources and the hub of one `zcam live`."""

    def __init__(self, profile: Profile, profile_name: str, max_fps: float = 30.0) -> None:
        settings = profile.stage
        port = getattr(settings, "port", None)
        if not settings.is_sim and (port is None or not is_owned_port(port)):
            got = repr(port) if port is not None else f"the stage of {settings.device_label}"
            raise InputError(
                f"stage.port: zcam live reaches a serial device through its owner (/dev/ttyUSB0, "
                f"a pty of zcam sim serve) or the emulator ('sim'), got {got}"
            )
        check_sim_camera(profile.camera.kind, settings)
        self.profile = profile
        self.profile_name = profile_name
        self.max_fps = max_fps
        self.feed = FrameFeed(Sensor(profile.sensor.bit_depth, profile.sensor.pixel_pitch_mm))
        self._devices = contextlib.ExitStack()
        self.stage: StageLink | None = None
        self.camera: CameraSource | None = None
        self.follower: RunFollower | None = None

    def open(self, follow: Path | None = None) -> None:
        """Open the devices and start the frame source (the camera, or the run `follow`)."""
        emulated, camera = self._open_devices()
        self.stage = StageLink(self.profile, self.changed, emulated)
        self.camera = CameraSource(
            camera, self.profile, self.feed, self.stage.reading_mm, self.max_fps, self.changed
        )
        self.stage.start()
        if follow is None:
            self.camera.start()
        else:
            self.follow(str(follow))

    def _open_devices(self) -> tuple[Any, Camera]:
        """(the emulated stage, connected, or None) and the camera, not yet open."""
        if self.profile.stage.is_sim:
            from zcam.rig.devices.simulated import open_sim_rig

            rig = self._devices.enter_context(open_sim_rig(self.profile))
            rig.stage.connect()
            return rig.stage, rig.camera
        if camera_backend(self.profile.camera.kind).renders_at_stage:
            from zcam.rig.devices.simulated import camera_at_reading

            camera, _truth = camera_at_reading(self.profile, self._known_reading)
            return None, camera
        return None, open_camera(self.profile)

    def _known_reading(self) -> float:
        """The stage reading the virtual camera renders at (CameraError while unknown)."""
        reading = None if self.stage is None else self.stage.reading_mm()
        if reading is None:
            raise CameraError("sim", "capture", detail="the stage reading is not known yet")
        return reading

    def close(self) -> None:
        """Stop the sources, stop a move of the page's, give the port and the camera back."""
        if self.follower is not None:
            self.follower.stop()
        if self.camera is not None and self.camera.running:
            self.camera.stop()
        self.feed.close()
        if self.stage is not None:
            self.stage.close()
        self._devices.close()

    def changed(self) -> None:
        self.feed.state_changed()

    # the page's requests

    def stage_request(self, op: str, value: Any = None) -> str:
        """home, jog (value: signed step mm), move (reading mm), gap (mm), stop, connect."""
        assert self.stage is not None
        if op == "stop":
            return self.stage.stop()
        if op == "connect":
            self.stage.connect()
            return "connecting"
        number = None
        if value is not None:
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise Refused(f"{op}: expected a number of mm, got {value!r:.40}") from None
        return self.stage.request(op, number)

    def set_camera(self, exposure_s: Any = None, gain: Any = None) -> str:
        """Set exposure (s) and/or gain within the profile's ranges; the values read back."""
        assert self.camera is not None
        if not self.camera.running:
            raise Refused("the camera is closed while a run is followed: back to live first")
        shown = []
        if exposure_s is not None:
            shown.append(f"exposure {self.camera.set_exposure(exposure_s):g} s")
        if gain is not None:
            shown.append(f"gain {self.camera.set_gain(gain):g}")
        return ", ".join(shown) or "nothing to set"

    def follow(self, path: str) -> str:
        """Follow the run folder `path` (it may not exist yet); the camera is closed."""
        assert self.camera is not None
        if not str(path).strip():
            raise Refused("run: expected the path of a run folder")
        if self.follower is not None:
            self.follower.stop()
        if self.camera.running:
            self.camera.stop()
        self.follower = RunFollower(Path(path).expanduser(), self.feed.publish, self.changed)
        self.follower.start()
        self.changed()
        return f"following {path}"

    def leave_run(self) -> str:
        """Stop following and go back to the camera."""
        assert self.camera is not None
        follower, self.follower = self.follower, None
        if follower is not None:
            follower.stop()
        if not self.camera.running:
            self.camera.start()
        self.changed()
        return "live"

    # what the page shows

    def snapshot(self) -> dict[str, Any]:
        assert self.stage is not None and self.camera is not None
        sensor, geometry = self.profile.sensor, self.profile.geometry
        return {
            "profile": {
                "name": self.profile_name,
                "shape": list(sensor.shape),
                "bit_depth": sensor.bit_depth,
                "pixel_pitch_mm": sensor.pixel_pitch_mm,
                "gap_at_stage_zero_mm": geometry.gap_at_stage_zero_mm,
                "gap_per_stage_mm": geometry.gap_per_stage_mm,
                "exposure_range_s": [0.0, MAX_SECONDS],
                "gain_min": 0.0,
            },
            "stage": self.stage.snapshot(),
            "camera": self.camera.settings() | {"running": self.camera.running},
            "run": None if self.follower is None else self.follower.progress(),
        }
