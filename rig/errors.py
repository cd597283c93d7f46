"""Typed errors of the rig (DESIGN.md §6), one small hierarchy.

    RigError (a ZcamError, zcam.config.errors)
    ├── StageError: StageTimeout, StageRejected, StageAlarm, StageLimit, StageDisconnected,
    │               StageNotHomed, StageStopped, PortBusy, ServiceLost
    ├── CameraError: CameraTimeout, StaleFrame, InvalidFrame
    ├── StorageError: a run folder could not be written (a full disk, a read-only folder)
    ├── SinkError: a frame sink of the acquisition raised (rig.engine)
    └── AcquisitionStopped: a run that ended early (its frames are kept)

`InputError` (zcam.config.errors) is the user's mistake in a profile, argument or file;
`DamagedRun` is one: a run whose frames fail verification (a missing chunk, a checksum
mismatch, a frame never taken). The `ExitCode` of a failure follows from its type
(`exit_code`): InputError 2, RigError (and every other ZcamError) 1, an interrupt 130 (a `StageStopped`, a stop sent from
another command, ends an action as Ctrl-C does: 130), and anything else is an internal error, 1. `zcam inspect` exits 3 (`ExitCode.PROBLEMS`) when the run it summarises has problems.

Each error names the device, the command and the reply (empty when there was none), and its
message is one line suitable for the command line.
"""

from __future__ import annotations

from enum import IntEnum

from zcam.config.errors import InputError, ZcamError


class RigError(ZcamError, RuntimeError):
    """A failure of a device on the rig."""

    def __init__(self, device: str, command: str, reply: str = "", detail: str = "") -> None:
        self.device = device
        self.command = command
        self.reply = reply
        self.detail = detail
        parts = [f"{device}: {detail or self.__class__.__name__}", f"command {command!r}"]
        if reply:
            parts.append(f"reply {reply!r}")
        super().__init__("; ".join(parts))


class StageError(RigError):
    """A stage failure."""


class StageTimeout(StageError):
    """No (complete) reply within the time the command needed."""


class StageRejected(StageError):
    """The controller refused the command (GRBL `error:N`, Zaber `RJ`)."""


class StageAlarm(StageError):
    """The controller is in alarm (GRBL `ALARM:N`, a Zaber fault flag)."""


class StageLimit(StageError):
    """A move outside the soft limits, refused before anything was sent."""


class StageDisconnected(StageError):
    """The port closed, or the controller reset and lost its position."""


class StageNotHomed(StageError):
    """The stage lost its position (a reset, an alarm) and must be homed before it moves;
    refused before any byte that moves it is sent."""


class StageStopped(StageError):
    """The action in progress was ended by a stop sent from another command
    (`zcam stage PROFILE stop` through the port's owner); the stage stopped decelerating."""


class PortBusy(StageError):
    """Another process owns the stage's port (`device` is the port, `detail` names the holder)."""

    def __init__(self, port: str, holder: str, stop_hint: str = "zcam stage PROFILE stop") -> None:
        self.holder = holder
        super().__init__(port, "open", detail=f"held by {holder}; {stop_hint} stops it from here")
        self.args = (f"stage.port {port}: {self.detail}",)

    def __str__(self) -> str:
        return str(self.args[0])

    def with_profile(self, profile_arg: str) -> PortBusy:
        """The same refusal with the stop command spelled for `profile_arg`."""
        return PortBusy(self.device, self.holder, f"zcam stage {profile_arg} stop")


class ServiceLost(StageError):
    """The port-owning service (`zcam stage PROFILE serve`) went away mid-request."""


class CameraError(RigError):
    """A camera failure."""


class CameraTimeout(CameraError):
    """No frame within the frame timeout."""


class StaleFrame(CameraError):
    """The camera delivered a frame it had delivered before (its frame number, or the engine's
    frame counter, did not advance)."""


class InvalidFrame(CameraError):
    """A frame that cannot be stored as it is: wrong shape or dtype, NaN, or values outside
    the stored dtype's range (which a cast would wrap around)."""


class StorageError(RigError):
    """Writing a run folder failed (`device` names the file, `detail` the OS error)."""


class SinkError(RigError):
    """A frame sink raised (`device` names the sink, `command` the frame); the run stopped with
    its frames kept. The sink's own exception is the `__cause__`."""


class DamagedRun(InputError):
    """A run whose frames do not all verify; `problems` has one line per damaged or missing
    frame (or range of frames)."""

    def __init__(self, message: str, problems: list[str]) -> None:
        super().__init__(message)
        self.problems = problems


class AcquisitionStopped(RigError):
    """An acquisition that ended before its last frame; every finished frame is kept.

    `interrupted` is true when it was stopped on request (Ctrl-C); acquiring again with
    `resume=True` (`zcam acquire … --resume`) continues it.
    """

    def __init__(
        self, run: str, reason: str, n_done: int, n_total: int, message: str, interrupted: bool
    ) -> None:
        self.run, self.reason, self.n_done, self.n_total = run, reason, n_done, n_total
        self.interrupted = interrupted
        self.device, self.command, self.reply = run, "acquire", ""
        self.detail = f"{reason} after {n_done}/{n_total} frames ({message})"
        RuntimeError.__init__(self, f"{run}: {self.detail}")


class ExitCode(IntEnum):
    """The exit codes of every `zcam` command (DESIGN.md §7)."""

    OK = 0
    FAILURE = 1
    INPUT = 2
    PROBLEMS = 3
    """`zcam inspect`: the run has problems (damaged or missing frames)."""
    INTERRUPTED = 130


def exit_code(error: BaseException) -> ExitCode:
    """The exit code that reports `error`: the user's input, a device or run, or an interrupt."""
    if isinstance(error, KeyboardInterrupt):
        return ExitCode.INTERRUPTED
    if isinstance(error, AcquisitionStopped) and error.interrupted:
        return ExitCode.INTERRUPTED
    if isinstance(error, StageStopped):
        return ExitCode.INTERRUPTED
    if isinstance(error, InputError):
        return ExitCode.INPUT
    return ExitCode.FAILURE
