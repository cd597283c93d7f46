"""The controller emulators by name: what `zcam sim serve` and the simulated rig start."""

from __future__ import annotations

from zcam.config.errors import InputError
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator, GrblEmulatorSettings
from zcam.sim.pty import PtyDevice
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

CONTROLLERS = ("grbl", "zaber")


def make_emulator(
    kind: str, time_scale: float = 1.0, faults: Faults | None = None, auto_reset: bool = True
) -> PtyDevice:
    """A stopped emulator of `kind` (`grbl` or `zaber`) with default settings and `faults`;
    `auto_reset=False` makes the GRBL board one whose port opening does not reset it."""
    if kind == "grbl":
        return GrblEmulator(
            GrblEmulatorSettings(time_scale=time_scale, auto_reset=auto_reset), faults
        )
    if kind == "zaber":
        return ZaberEmulator(ZaberEmulatorSettings(time_scale=time_scale), faults)
    raise InputError(f"controller: expected one of {', '.join(CONTROLLERS)}, got {kind!r}")
