"""Acquire a profile's z-stack into a run folder, or resume one (`zcam acquire`).

The plan is expanded and checked against the soft limits, and the output folder is checked,
before any device is opened, so a refused plan or folder never sends a byte. A new run needs a
folder that does not exist, in a parent where a folder can be made (tried for real, so a
read-only file system is found before the stage moves). A folder without run.json and without
frames (empty, or left by a start killed before its record was written) is replaced, with a
warning, both by a new run and by `resume=True`. A resumed run needs the profile it was started
with, and something left to do: a completed run whose frames all verify is refused; one whose
frames are all there but whose record never said so (its last record write failed) is marked
completed without opening the devices.

The run folder is made only once the devices are up, so a start that fails (an unhomed bench
stage, `StageNotHomed`; a port another command holds, `PortBusy`; no camera) leaves none. The
camera's frames must be the profile's `sensor.shape` and `sensor.bit_depth`
(`rig.devices.camera.check_camera_frames`): the profile's own devices are checked when the
camera opens, before the stage homes or moves, and any opener's once they are up. A run that
ends before its last frame raises `AcquisitionStopped` (its finished frames are kept,
and `resume=True` continues it).

Sinks (`rig.engine.FrameSink`) given to `acquire` see every frame of the session in plan order,
each once it is on disk, then the session's end; a sink that raises stops the run with its frames
kept (`AcquisitionStopped`, resumable), and the run on disk is the same with or without sinks.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from zcam.config.arguments import as_path, checked_bool, shown
from zcam.config.errors import InputError
from zcam.config.names import option
from zcam.config.profile import Profile, load_profile
from zcam.rig.devices.camera import Camera, check_camera_frames
from zcam.rig.devices.opener import DeviceOpener, open_devices
from zcam.rig.engine import Engine, FinishReason, FrameSink, RunState, RunStatus, StageSteps
from zcam.rig.errors import AcquisitionStopped
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import (
    RECORD_NAME,
    Run,
    RunWriter,
    check_new_run_folder,
    leftover_folder,
    open_run,
    remove_leftover,
)

log = logging.getLogger(__name__)

ProfileSource = Profile | str | Path
"""A validated profile, a bundled profile's name, or the path of a profile file."""


def as_profile(source: ProfileSource) -> Profile:
    """`source` as a validated profile (InputError naming the file when it is not one, or the
    parameter `profile` when it is neither a Profile nor a path)."""
    if isinstance(source, Profile):
        return source
    what = "a Profile, a bundled profile's name or a profile file"
    return load_profile(as_path("profile", source, what))


def checked_sinks(sinks: object) -> tuple[FrameSink, ...]:
    """`sinks` as a tuple of `FrameSink`s, or InputError naming the parameter."""
    if isinstance(sinks, list | tuple) and all(
        isinstance(s, FrameSink) and not isinstance(s, type) for s in sinks
    ):
        return tuple(sinks)
    raise InputError(
        "sinks: expected a list of FrameSink objects (with methods frame(event, frame, "
        f"metadata) and finished(status)), got {shown(sinks)}"
    )


def _frame_dtype(camera: Camera, profile: Profile) -> np.dtype:
    return np.dtype(camera.dtype) if profile.plan.n_average == 1 else np.dtype(np.float32)


def _finish_without_devices(writer: RunWriter, out: Path, n_events: int) -> RunStatus:
    """Resume a run that holds every frame: refuse a completed one, else record it completed."""
    try:
        if writer.record["status"] == "completed":
            raise InputError(
                f"{out}: already completed, every frame verified; nothing to resume "
                f"(choose a new {option('out')} to take another run)"
            )
        log.info("%s: every frame is already there; marking the run completed", out)
        writer.begin_session("resume", writer.record.get("firmware", {}))
        writer.end_session("completed", "every frame was already there")
    finally:
        writer.close()
    return RunStatus(
        state=RunState.COMPLETED,
        reason=FinishReason.COMPLETED,
        n_done=n_events,
        n_total=n_events,
        message="completed",
    )


def run_acquisition(
    profile: Profile,
    out: Path,
    *,
    resume: bool = False,
    home: bool = False,
    progress: bool = False,
    devices: DeviceOpener = open_devices,
    callbacks: tuple[Callable[[RunStatus], None], ...] = (),
    sinks: Sequence[FrameSink] = (),
) -> RunStatus:
    """Acquire (or resume) the profile's plan into `out`; return the engine's final status.

    The plan and the output folder are checked before any device is opened. `devices` opens
    the stage and camera (the profile's own by default); `callbacks` see every status change,
    `sinks` every frame once it is on disk (rig.engine).
    """
    plan = checked_plan(profile)
    if leftover_folder(out):
        warnings.warn(
            f"{out}: a folder without {RECORD_NAME} and without frames (empty, or left by a "
            "start that was killed); replacing it with a new run",
            stacklevel=2,
        )
        remove_leftover(out)
        resume = False
    writer: RunWriter | None = None
    if resume:
        if not out.exists() and not out.is_symlink():
            raise InputError(f"{out}: no such run to resume")
        writer, _ = RunWriter.resume(out, profile)
        if all(writer.is_done(event) for event in plan.events):
            return _finish_without_devices(writer, out, len(plan.events))
    else:
        check_new_run_folder(out)
    try:
        with devices(profile, home) as rig:
            dtype = _frame_dtype(rig.camera, profile)
            check_camera_frames(rig.camera, profile.sensor)
            if writer is None:
                writer = RunWriter.create(out, profile, plan, rig.camera.shape, dtype)
            else:
                writer.check_frame_layout(rig.camera.shape, dtype)
            if rig.write_truth is not None:
                rig.write_truth(out)
            engine = Engine(
                rig.stage,
                rig.camera,
                writer,
                plan.events,
                retries=profile.plan.retries,
                discard_frames=profile.camera.discard_frames,
                progress=progress,
                callbacks=callbacks,
                sinks=sinks,
                session="resume" if resume else "start",
                steps=StageSteps.from_settings(profile.stage),
            )
            return engine.run()
    finally:
        if writer is not None:
            writer.close()


def stopped_error(out: Path, status: RunStatus) -> AcquisitionStopped:
    """The error that reports a run which ended before its last frame."""
    return AcquisitionStopped(
        str(out),
        status.reason.value if status.reason else "stopped",
        status.n_done,
        status.n_total,
        status.message,
        interrupted=status.reason is FinishReason.INTERRUPTED,
    )


def acquire(
    profile: ProfileSource,
    out: str | Path,
    *,
    resume: bool = False,
    home: bool = False,
    progress: bool = True,
    sinks: Sequence[FrameSink] = (),
) -> Run:
    """Acquire the profile's z-stack into the run folder `out` and return the run.

    Parameters
    ----------
    profile
        A `Profile`, a bundled profile's name (``"sim"``) or a profile file (``rig.toml``).
        ``stage.port = "sim"`` acquires on the simulated rig.
    out
        The run folder: it must not exist, unless `resume` is true.
    resume
        Continue an interrupted run in `out` with the profile it was started with; frames
        already verified are kept and none is taken twice.
    home
        Home the stage before the first move (a simulated stage is homed whenever its
        controller needs it).
    progress
        Show a progress bar on stderr.
    sinks
        `FrameSink`s (``frame(event, frame, metadata)`` and ``finished(status)``) that see
        every frame of this session in plan order, each once it is on disk, with its event
        (``index``, ``gap_mm``) and its journal line, called on the frame writer's thread; then
        the session's final status. A sink that raises stops the run (frames kept, resumable).

    Returns
    -------
    Run
        The completed run, opened for reading.

    Raises
    ------
    InputError
        The profile, the plan (soft limits) or `out` is invalid; nothing has moved.
    AcquisitionStopped
        The run ended early (a device failure, a sink that raised, or an interrupt); its
        frames are kept.
    RigError
        A device failed before the run began.
    """
    out = as_path("out", out)
    status = run_acquisition(
        as_profile(profile),
        out,
        resume=checked_bool("resume", resume),
        home=checked_bool("home", home),
        progress=checked_bool("progress", progress),
        sinks=checked_sinks(sinks),
    )
    if status.state is not RunState.COMPLETED:
        raise stopped_error(out, status)
    return open_run(out)
