"""The Z stage of a Micro-Manager configuration through pymmcore-plus (the `micromanager` extra):
a `StageBase` over MMCore's focus drive, as `config.stage.MicroManagerStage` describes.

The core is pymmcore-plus's `UniMMCore` (as for the Micro-Manager camera): it loads the C++
adapters of a Micro-Manager installation and devices written in Python (`#py pyDevice,…` lines
of the `.cfg`), so the same driver moves a lab's own stage and, in the tests, a Python
`StageDevice`. The stage is the profile's `device` label, or the configuration's Core-Focus, and
must be a Stage device.

Units: MMCore positions are µm, stage readings mm. A move is `setPosition`, waited for by
polling `deviceBusy` (a stop ends the wait, and a move still busy past its time at the profile's
speed is stopped, then a `StageTimeout`); the read-back is `getPosition`. Homing is MMCore's
`home`, waited for the same way. Every rule above the device (soft limits, the safe gap, the
unhomed refusal, the homing and read-back checks, the stop flag) is `StageBase`'s: MMCore's own
limits, where the device has any, come second. MMCore's errors (RuntimeError) are
`StageError`s naming the device and the call; closing unloads every device of the
configuration.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import TypeVar

from pymmcore_plus import DeviceType
from pymmcore_plus.experimental.unicore import UniMMCore

from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings
from zcam.config.stage import MicroManagerStage
from zcam.rig.devices.micromanager_camera import quiet_discovery
from zcam.rig.devices.stage import Reached, StageBase
from zcam.rig.devices.timing import move_duration_s
from zcam.rig.errors import StageError, StageRejected, StageTimeout

UM_PER_MM = 1000.0
POLL_S = 0.002
"""How often a wait for the device looks at `deviceBusy`."""

_T = TypeVar("_T")


class MicroManagerStageDriver(StageBase):
    """The Z stage of a Micro-Manager configuration, through pymmcore-plus."""

    settings: MicroManagerStage

    def __init__(
        self, settings: MicroManagerStage, geometry: GeometrySettings | None = None
    ) -> None:
        super().__init__(settings, f"micromanager {settings.device or 'Core-Focus'}", geometry)
        self.core: UniMMCore | None = None
        self.label = ""
        self._firmware = ""

    @property
    def firmware(self) -> str:
        """The device's adapter, name and description, as MMCore has them."""
        return self._firmware

    def _do_connect(self) -> None:
        settings = self.settings
        core = UniMMCore()
        if settings.micromanager_path is not None:
            core.setDeviceAdapterSearchPaths([str(settings.micromanager_path)])
        self.core = core
        try:
            with quiet_discovery():
                self._call(
                    "loadSystemConfiguration",
                    core.loadSystemConfiguration,
                    str(settings.config_file),
                )
            label = settings.device or core.getFocusDevice()
            stages = [str(d) for d in core.getLoadedDevicesOfType(DeviceType.Stage)]
            if label not in stages:
                raise InputError(
                    f"stage.device: {settings.config_file.name} has no Z stage "
                    f"{label or '(no Core-Focus)'!r}; its Z stages: {', '.join(stages) or 'none'}"
                )
            self.label = label
            self.name = f"micromanager {label}"
            self._firmware = (
                f"{core.getDeviceLibrary(label)} {core.getDeviceName(label)}: "
                f"{core.getDeviceDescription(label)}"
            )
        except BaseException:
            self._do_close()
            raise

    def _do_close(self) -> None:
        core, self.core = self.core, None
        if core is not None:
            with contextlib.suppress(RuntimeError):
                core.unloadAllDevices()

    def _core(self, command: str) -> UniMMCore:
        if self.core is None:
            raise StageError(self.name, command, detail="not connected")
        return self.core

    def _call(self, command: str, call: Callable[..., _T], *args: object) -> _T:
        """An MMCore call, its RuntimeError a StageRejected naming the device and the call."""
        try:
            return call(*args)
        except RuntimeError as exc:
            raise StageRejected(self.name, command, detail=f"MMCore: {exc}") from exc

    def _do_position(self) -> float:
        core = self._core("getPosition")
        return float(self._call("getPosition", core.getPosition, self.label)) / UM_PER_MM

    def _do_move_to(self, target_mm: float) -> Reached:
        core = self._core("setPosition")
        start_mm = self._do_position()
        target_um = target_mm * UM_PER_MM
        command = f"setPosition {self.label} {target_um:.3f}"
        self._call(command, core.setPosition, self.label, target_um)
        motion_s = move_duration_s(
            target_mm - start_mm, self.settings.max_speed_mm_s, self.settings.accel_mm_s2
        )
        self._wait(command, motion_s + self.settings.timeout_margin_s)
        readback_mm = self._do_position()
        return Reached(
            readback_mm, command=command, device_position=f"{readback_mm * UM_PER_MM:.3f} µm"
        )

    def _do_home(self) -> Reached:
        core = self._core("home")
        self._call("home", core.home, self.label)
        travel_s = move_duration_s(
            self.settings.homing_travel_mm,
            self.settings.homing_speed_mm_s,
            self.settings.accel_mm_s2,
        )
        self._wait("home", travel_s + self.settings.timeout_margin_s)
        reading_mm = self._do_position()
        return Reached(
            reading_mm, command="home", device_position=f"{reading_mm * UM_PER_MM:.3f} µm"
        )

    def _do_stop(self) -> None:
        core = self._core("stop")
        self._call("stop", core.stop, self.label)
        decel_s = self.settings.max_speed_mm_s / self.settings.accel_mm_s2
        self._wait("stop", decel_s + self.settings.timeout_margin_s, stopping=True)

    def _wait(self, command: str, timeout_s: float, stopping: bool = False) -> None:
        """Until the device is no longer busy; a stop ends the wait (not the stop's own), and a
        device still busy past `timeout_s` is stopped, then a StageTimeout."""
        core = self._core(command)
        deadline = time.monotonic() + timeout_s
        while self._call(command, core.deviceBusy, self.label):
            if not stopping:
                self._check_stop(command)
            if time.monotonic() > deadline:
                detail = f"still busy after {timeout_s:.2f} s"
                if not stopping:
                    with self._stopping():
                        self._do_stop()
                    detail += f"; stopped it at reading {self._do_position():.4f} mm"
                raise StageTimeout(self.name, command, detail=detail)
            time.sleep(POLL_S)
