"""The acquisition engine: an explicit state machine that turns plan events into stored frames.

    IDLE → PREPARING → ACQUIRING ⇄ PAUSED → FINISHING → COMPLETED | CANCELLED | FAILED

For each event the engine moves the stage to the event's approach position, then to its target
with the settle time (`Stage.move_to` returns after completion and read-back), drops the camera's
stale frames (a live camera's: a recorded source has none, rig.devices.camera), captures, and
emits the frame to its sinks (below; the run writer's journal first) while it already moves
to the next event. It never recomputes
geometry: positions come from the events. `RunStatus.n_done` counts frames acquired while the run
goes on and frames committed (journalled) once it has ended. Each journal line holds the commanded
position, the read-back, and the stage reading calibration and reconstruction use (`stage_mm`,
DESIGN.md §4): the commanded position quantized to whole steps when the read-back agrees with it
within the read-back's resolution (`StageSteps`), else the read-back. A camera that reports its
device's values (`Reporting`) adds them: its description to the session's record
(`camera_device`), each frame's values (a timestamp, a temperature, MMCore's tags) to its journal
line (`camera_frames`); a camera without any adds nothing, so such runs are as before.

Every frame is checked before it is handed over (`RunWriter.check_frame`: shape, dtype, values
that fit the stored dtype, no NaN). A stage timeout or rejected command, a camera timeout, a stale
frame of a live camera (its frame counter did not advance, or the frame equals the previous one
taken elsewhere) or an invalid frame fails the attempt; the event is tried again up to `retries`
times and every failed attempt is journalled with the frame. A stage alarm or disconnect, an exhausted
retry count, a storage error, Ctrl-C or a stop sent from another command (`StageStopped`:
the stage is already stopped) ends the run: every finished frame is kept and the run is
marked interrupted, so it can be resumed. A storage error in the writer's thread ends the run at
the next hand-over or event boundary. Errors are labelled by the device they came from: an
OSError raised by a camera call is a `CameraError`, by a stage call a `StageError`; only the run
writer raises `StorageError`. A run whose frames are all committed but whose final record cannot
be written (a full disk) has failed, not completed: its record still says "running", which
readers report as interrupted, and a resume writes it.

Cancel and pause are requests honoured at event boundaries. SIGINT (when the engine runs in the
main thread) interrupts the current device call at once, except while a frame is being handed to
the writer. Teardown is a list of guarded steps that always runs (stop the stage unless the run
completed, wait for the frame writer to commit every frame handed over, restore the SIGINT
handler, close the progress bar, write the run record, then tell the sinks the outcome); each
step is logged, and a failing step never hides the error that ended the run. Observers read
`Engine.status`, a frozen snapshot, or pass callbacks.

Sinks. The engine sequences the events; what is done with each frame is its sinks' business. The
run writer is the first sink: a `FrameWriter` thread stores the frame's chunk and then its
journal line (both fsync'd: the frame is durable), and only then tells the other sinks
(`FrameSink`s given as `Engine(sinks=…)` or `zcam.acquire(sinks=…)`: a live view, a writer of
another format, a user's check), in the order given. So no sink sees a frame that a crash could
lose, and the engine's next move still overlaps the writes. A sink gets every frame of the
session in plan order, `frame(event, frame, metadata)`: the event (kind, index, gap_mm,
target), the frame as stored and its journal line (commanded, read-back and stage positions,
exposure, timestamps, checksum), both read-only; then `finished(status)` once, with the
engine's final status.

Threads: `frame` is called on the frame writer's thread, for one frame and one sink at a time;
`finished` on the thread that ran `Engine.run`, after the writer's thread has stopped. So a sink
needs a lock only for what it shares with a thread of its own (a web server's). It must return
quickly: while it works, later frames wait for their journal lines, and once the writer's few
pending frames are full the engine waits too; slow work belongs on a thread of the sink's own.
A sink that raises stops the run cleanly: no sink hears of a later frame, the frames already
handed over are still journalled, and the engine ends the run at its next event boundary
(`FinishReason.SINK_ERROR`, a `SinkError` naming the sink and caused by its exception), the stage
stopped, the frames kept, the run resumable. A `finished` that raises is logged; the outcome,
already on disk, stands.
"""

from __future__ import annotations

import enum
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm

from zcam.config.errors import InputError
from zcam.config.stage import StageBlock
from zcam.rig.devices.camera import Camera, Reporting, Shutter
from zcam.rig.devices.stage import Stage
from zcam.rig.errors import (
    CameraError,
    CameraTimeout,
    InvalidFrame,
    RigError,
    SinkError,
    StageError,
    StageRejected,
    StageStopped,
    StageTimeout,
    StaleFrame,
    StorageError,
)
from zcam.rig.plan import Event
from zcam.rig.storage.runs import FrameWriter, RunWriter

log = logging.getLogger(__name__)


class RunState(enum.Enum):
    IDLE = "idle"
    PREPARING = "preparing"
    ACQUIRING = "acquiring"
    PAUSED = "paused"
    FINISHING = "finishing"
    COMPLETED = "completed"
    CANCELLED = "cancelled"
    FAILED = "failed"


class FinishReason(enum.Enum):
    COMPLETED = "completed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"
    STAGE_ERROR = "stage error"
    CAMERA_ERROR = "camera error"
    STORAGE_ERROR = "storage error"
    SINK_ERROR = "sink error"
    ERROR = "error"


RETRYABLE = (StageTimeout, StageRejected, CameraTimeout, StaleFrame, InvalidFrame)


@dataclass(frozen=True)
class RunStatus:
    """A snapshot of the engine, safe to read from any thread."""

    state: RunState = RunState.IDLE
    reason: FinishReason | None = None
    n_done: int = 0
    n_total: int = 0
    event: Event | None = None
    position_mm: float | None = None
    elapsed_s: float = 0.0
    eta_s: float | None = None
    retries: int = 0
    message: str = ""


@dataclass(frozen=True)
class Attempt:
    """A failed try at one event."""

    attempt: int
    error: str
    at: float = field(default_factory=time.time)


StatusCallback = Callable[[RunStatus], None]


@runtime_checkable
class FrameSink(Protocol):
    """Receives every frame of an acquisition session once it is durable, then the session's
    end (the module docstring's "Sinks": order, metadata, threads, errors)."""

    def frame(self, event: Event, frame: np.ndarray, metadata: Mapping[str, Any]) -> None:
        """One frame, in plan order: its event, the frame as stored and its journal line
        (both read-only), on the frame writer's thread."""

    def finished(self, status: RunStatus) -> None:
        """The session has ended with `status` (the engine's final one); no frame follows."""


def sink_name(sink: FrameSink) -> str:
    """How messages name a sink: its class."""
    return f"sink {type(sink).__qualname__}"


@dataclass(frozen=True)
class StageSteps:
    """How finely a stage moves and reports: its steps per mm (None when the profile does not
    say) and the read-back's resolution (mm)."""

    steps_per_mm: float | None = None
    readback_resolution_mm: float = 0.0

    @classmethod
    def from_settings(cls, settings: StageBlock) -> StageSteps:
        """From the profile: the step grid its stage backend declares (`StageBlock.step_grid`)."""
        grid = settings.step_grid
        return cls(grid.steps_per_mm, grid.readback_resolution_mm)

    def stage_mm(self, commanded_mm: float, readback_mm: float) -> tuple[float, str]:
        """The stage reading of a frame and where it came from ("commanded" or "readback"):
        the commanded position in whole steps when the read-back agrees with it within half
        the read-back's resolution."""
        if self.steps_per_mm is None:
            return readback_mm, "readback"
        quantized = round(commanded_mm * self.steps_per_mm) / self.steps_per_mm
        if abs(readback_mm - quantized) <= self.readback_resolution_mm / 2 + 1e-9:
            return quantized, "commanded"
        return readback_mm, "readback"


_ESSENTIAL_STEPS = ("wait for the frame writer", "write run record")
"""Teardown steps without which a run that took every frame has still not completed."""


class Engine:
    """Runs events against a stage, a camera and a run writer.

    The devices are connected and opened by the caller, who also closes them.
    """

    def __init__(
        self,
        stage: Stage,
        camera: Camera,
        writer: RunWriter,
        events: Sequence[Event],
        *,
        retries: int = 2,
        discard_frames: int = 0,
        callbacks: Sequence[StatusCallback] = (),
        sinks: Sequence[FrameSink] = (),
        progress: bool = False,
        session: str = "start",
        steps: StageSteps = StageSteps(),
    ) -> None:
        if retries < 0:
            raise InputError(f"retries: expected ≥ 0, got {retries}")
        self.stage = stage
        self.camera = camera
        self.writer = writer
        self.events = tuple(events)
        self.retries = retries
        self.discard_frames = discard_frames
        self.callbacks = list(callbacks)
        self.sinks = tuple(sinks)
        self.progress = progress
        self.session = session
        self.steps = steps
        self._status = RunStatus(n_total=len(self.events))
        self._lock = threading.Lock()
        self._resume = threading.Event()
        self._resume.set()
        self._cancel = False
        self._critical = False
        self._sigint_pending = False
        self._previous_handler: Any = None
        self._bar: tqdm | None = None
        self._frames: FrameWriter | None = None
        self._sink_error: SinkError | None = None
        self._previous: tuple[Event, np.ndarray] | None = None
        self._t0 = 0.0
        self._n_done_session = 0
        self.error: BaseException | None = None

    @property
    def status(self) -> RunStatus:
        with self._lock:
            return self._status

    def request_cancel(self) -> None:
        """Stop after the current event (the stage then stops where it is)."""
        self._cancel = True
        self._resume.set()

    def request_pause(self) -> None:
        """Wait at the next event boundary until `request_resume`."""
        self._resume.clear()

    def request_resume(self) -> None:
        self._resume.set()

    def _update(self, **changes: Any) -> RunStatus:
        with self._lock:
            if self._t0:
                changes.setdefault("elapsed_s", time.monotonic() - self._t0)
            self._status = replace(self._status, **changes)
            status = self._status
        for callback in self.callbacks:
            callback(status)
        return status

    def run(self) -> RunStatus:
        """Acquire every event not yet in the run; return the final status."""
        todo = [e for e in self.events if not self.writer.is_done(e)]
        n_done = len(self.events) - len(todo)
        self._t0 = time.monotonic()
        self._update(state=RunState.PREPARING, n_done=n_done)
        reason = FinishReason.COMPLETED
        error: BaseException | None = None
        try:
            self._prepare(len(todo))
            for event in todo:
                if not self._boundary():
                    reason = FinishReason.CANCELLED
                    break
                self._acquire(event)
            if self._frames is not None:
                self._frames.flush()
            self._check_sinks()
        except (KeyboardInterrupt, StageStopped) as exc:
            reason, error = FinishReason.INTERRUPTED, exc
        except SinkError as exc:
            reason, error = FinishReason.SINK_ERROR, exc
        except StorageError as exc:
            reason, error = FinishReason.STORAGE_ERROR, exc
        except CameraError as exc:
            reason, error = FinishReason.CAMERA_ERROR, exc
        except RigError as exc:
            reason, error = FinishReason.STAGE_ERROR, exc
        except Exception as exc:
            reason, error = FinishReason.ERROR, exc
        return self._teardown(reason, error)

    def _prepare(self, n_todo: int) -> None:
        firmware: dict[str, Any] = {"stage": self.stage.firmware, "camera": self.camera.name}
        if isinstance(self.camera, Reporting) and self.camera.description:
            firmware["camera_device"] = self.camera.description
        self.writer.begin_session(self.session, firmware)
        self._frames = FrameWriter(self.writer, committed=self._emit if self.sinks else None)
        if self.progress:
            self._bar = tqdm(
                total=len(self.events),
                initial=self.status.n_done,
                unit="frame",
                file=sys.stderr,
                dynamic_ncols=True,
            )
        if threading.current_thread() is threading.main_thread():
            self._previous_handler = signal.signal(signal.SIGINT, self._on_sigint)
        self._update(state=RunState.ACQUIRING, eta_s=None if n_todo else 0.0)

    def _on_sigint(self, signum: int, frame: Any) -> None:
        if self._critical:
            self._sigint_pending = True
            return
        raise KeyboardInterrupt

    def _emit(self, event: Event, frame: np.ndarray, entry: dict[str, Any]) -> None:
        """Tell every sink of a frame the writer has committed (on the writer's thread), until
        one raises: its error ends the run at the next boundary (`_check_sinks`)."""
        if self._sink_error is not None:
            return
        view = frame.view()
        view.flags.writeable = False
        metadata = MappingProxyType(entry)
        for sink in self.sinks:
            try:
                sink.frame(event, view, metadata)
            except Exception as exc:
                error = SinkError(
                    sink_name(sink),
                    f"{event.kind} {event.index}",
                    detail=f"{exc.__class__.__name__}: {exc}",
                )
                error.__cause__ = exc
                self._sink_error = error
                log.error("%s", error)
                return

    def _check_sinks(self) -> None:
        if self._sink_error is not None:
            raise self._sink_error

    def _boundary(self) -> bool:
        """Raise a writer's or a sink's error; honour pause and cancel requests; False when the
        run should stop."""
        if self._frames is not None:
            self._frames.check()
        self._check_sinks()
        if not self._resume.is_set():
            self._update(state=RunState.PAUSED)
            log.info("paused")
            self._resume.wait()
            self._update(state=RunState.ACQUIRING)
        return not self._cancel

    def _acquire(self, event: Event) -> None:
        failures: list[Attempt] = []
        while True:
            try:
                frame, info = self._attempt(event)
                break
            except RETRYABLE as exc:
                failures.append(Attempt(len(failures) + 1, f"{exc.__class__.__name__}: {exc}"))
                log.warning(
                    "%s %d attempt %d failed: %s", event.kind, event.index, len(failures), exc
                )
                self._update(retries=self.status.retries + 1, message=failures[-1].error)
                if len(failures) > self.retries:
                    raise
        info["attempts"] = len(failures) + 1
        info["failed_attempts"] = [vars(a) for a in failures]
        assert self._frames is not None
        self._critical = True
        try:
            self._frames.submit(event, frame, info)
        finally:
            self._critical = False
        self._previous = (event, frame)
        self._n_done_session += 1
        self._advance(event, info["readback_mm"])
        if self._sigint_pending:
            raise KeyboardInterrupt

    def _attempt(self, event: Event) -> tuple[np.ndarray, dict[str, Any]]:
        started = time.time()
        try:
            self.stage.move_to(event.approach_mm)
            readback_mm = self.stage.move_to(event.target_mm, event.settle_s)
        except OSError as exc:
            raise StageError(
                self.stage.name, "move", detail=f"{exc.__class__.__name__}: {exc}"
            ) from exc
        self._update(position_mm=readback_mm, event=event)
        try:
            captured, frame, counter = self._capture(event)
        except OSError as exc:
            raise CameraError(
                self.camera.name, "capture", detail=f"{exc.__class__.__name__}: {exc}"
            ) from exc
        self._check_fresh(event, frame, counter)
        frame = self.writer.check_frame(event.kind, frame, self.camera.name)
        stage_mm, stage_from = self.steps.stage_mm(event.target_mm, readback_mm)
        info = {
            "commanded_mm": event.target_mm,
            "approach_mm": event.approach_mm,
            "readback_mm": readback_mm,
            "stage_mm": stage_mm,
            "stage_from": stage_from,
            "exposure_s": self.camera.exposure(),
            "n_average": event.n_average,
            "frame_counter": self.camera.frame_counter,
            "move_started": started,
            "captured": captured,
        }
        if isinstance(self.camera, Reporting) and (frames := self.camera.frame_metadata):
            info["camera_frames"] = frames
        return frame, info

    def _capture(self, event: Event) -> tuple[float, np.ndarray, int]:
        """(time of the capture, the frame, the frame counter before it) after exposure,
        shutter and discarding are set up for the event."""
        if not math.isclose(self.camera.exposure(), event.exposure_s, rel_tol=1e-6):
            self.camera.set_exposure(event.exposure_s)
        if isinstance(self.camera, Shutter):
            self.camera.set_shutter(event.kind == "dark")
        if self.camera.live:
            self.camera.discard(self.discard_frames)
        counter = self.camera.frame_counter
        captured = time.time()
        return captured, self.camera.capture(event.n_average, raw=event.n_average == 1), counter

    def _check_fresh(self, event: Event, frame: np.ndarray, counter_before: int) -> None:
        if not self.camera.live:
            return
        advanced = self.camera.frame_counter - counter_before
        if advanced < event.n_average:
            raise StaleFrame(
                self.camera.name,
                "capture",
                detail=f"stale frame: the frame counter advanced by {advanced}, "
                f"expected {event.n_average}",
            )
        if self._previous is not None:
            previous_event, previous_frame = self._previous
            moved = previous_event.target_mm != event.target_mm
            if moved and np.array_equal(previous_frame, frame):
                raise StaleFrame(
                    self.camera.name,
                    "capture",
                    detail="stale frame: identical to the frame at the previous position",
                )

    def _advance(self, event: Event, readback_mm: float) -> None:
        n_done = self.status.n_done + 1
        elapsed_s = time.monotonic() - self._t0
        remaining = len(self.events) - n_done
        eta_s = elapsed_s / self._n_done_session * remaining
        self._update(n_done=n_done, event=event, position_mm=readback_mm, eta_s=eta_s)
        if self._bar is not None:
            self._bar.set_postfix_str(
                f"{event.kind} {event.index} at {readback_mm:.4f} mm (gap {event.gap_mm:.4f} mm)",
                refresh=False,
            )
            self._bar.update(1)

    def _teardown(self, reason: FinishReason, error: BaseException | None) -> RunStatus:
        self._critical = True
        self.error = error
        self._update(state=RunState.FINISHING, reason=reason)
        if error is not None:
            message = str(error) or error.__class__.__name__
            if isinstance(error, KeyboardInterrupt):
                message = "interrupted (SIGINT)"
        else:
            message = reason.value
        status = {FinishReason.COMPLETED: "completed", FinishReason.CANCELLED: "cancelled"}.get(
            reason, "interrupted"
        )
        steps: list[tuple[str, Callable[[], None]]] = []
        if reason is not FinishReason.COMPLETED and not isinstance(error, StageStopped):
            steps.append(("stop stage", self.stage.stop))
        steps += [
            ("wait for the frame writer", self._close_frames),
            ("restore SIGINT handler", self._restore_sigint),
            ("close progress bar", self._close_bar),
            ("write run record", lambda: self.writer.end_session(status, message)),
        ]
        for name, step in steps:
            try:
                step()
                log.debug("teardown: %s: ok", name)
            except Exception as exc:
                if reason is FinishReason.COMPLETED and name in _ESSENTIAL_STEPS:
                    reason, self.error = FinishReason.STORAGE_ERROR, exc
                    message = f"{name} failed: {exc}"
                    self._update(reason=reason)
                elif isinstance(exc, StorageError) and reason is FinishReason.STORAGE_ERROR:
                    message = f"{message}; the run record could not be updated either"
                    log.debug("teardown: %s failed: %s", name, exc)
                else:
                    log.error("teardown: %s failed: %s: %s", name, exc.__class__.__name__, exc)
        final = {
            FinishReason.COMPLETED: RunState.COMPLETED,
            FinishReason.CANCELLED: RunState.CANCELLED,
        }.get(reason, RunState.FAILED)
        n_done = sum(1 for event in self.events if self.writer.is_done(event))
        outcome = self._update(state=final, message=message, n_done=n_done)
        for sink in self.sinks:
            try:
                sink.finished(outcome)
            except Exception as exc:
                log.error(
                    "teardown: %s: finished failed: %s: %s",
                    sink_name(sink),
                    type(exc).__name__,
                    exc,
                )
        return outcome

    def _close_frames(self) -> None:
        """Wait for every frame handed over; an error other than the one that ended the run
        fails this step."""
        if self._frames is None:
            return
        frames, self._frames = self._frames, None
        try:
            frames.close()
        except BaseException as exc:
            if exc is not self.error:
                raise

    def _restore_sigint(self) -> None:
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, self._previous_handler)
            self._previous_handler = None

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
