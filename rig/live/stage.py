"""The page's way to the stage: always through the port's owner (DESIGN.md §6).

`zcam live` never opens a port that another process owns. A poller thread looks at the port's
owner (rig.devices.ownership) and takes one of these modes:

- `service`: `zcam stage PROFILE serve` owns the port; every request goes to it
  (`ServiceStage`, which checks soft limits and the homing move against this profile first);
- `held`: a command at work owns it (`zcam acquire`, `zcam stage PROFILE move`); it takes only
  `stop` from here, and the page says who holds it;
- `owner`: nobody owned it, so this process does, as the port-owning service (`OwnedStage`
  with `service=True`, as `serve` holds it): `zcam acquire PROFILE` and `zcam stage PROFILE …`
  in other terminals work through it, and its homing survives between them. The page's own
  requests go through its control socket too, so they queue with theirs;
- `free`: nobody owns it and this process does not take it (the last owner was this one, and
  `zcam stage PROFILE release` gave it back); the page's Connect takes it;
- `sim`: `stage.port = "sim"`, an emulator inside this process (no port to own); requests go to
  its driver directly.

Every motion request is checked here before anything is sent, by the checks the command line
uses (`check_soft_limits`, `check_homing_move`; a gap is mapped through the profile's geometry
first), and refused (`Refused`, one line the page shows) when it fails them, when the stage is
not homed, when a request is already moving it, or when the owner takes only stop. An accepted
request runs in a thread of its own on a session of its own, so that a stop, which ends the
sessions open before it, never leaves the page with a cancelled one. `stop` goes through the
owner's control socket in every mode but `sim` (`request_stop`, as `zcam stage PROFILE stop`),
so it works whatever is moving the stage. The poller reads the stage every `POLL_S` while no
request of the page's is moving it (the owner answers one request at a time, so a reading
waits for a move of another command to end).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from zcam.config.errors import InputError
from zcam.config.profile import Profile
from zcam.config.stage import SerialStageBlock
from zcam.rig.devices.factory import stage_driver
from zcam.rig.devices.ownership import holder, is_owned_port
from zcam.rig.devices.service import OwnedStage, ServiceStage, request_stop
from zcam.rig.devices.stage import check_homing_move, check_soft_limits
from zcam.rig.errors import PortBusy, ServiceLost, StageError, StageStopped

log = logging.getLogger(__name__)

POLL_S = 0.25


def _log_request(line: str) -> None:
    """A request to this process's service, as `serve` prints them (readings only at debug)."""
    quiet = line.startswith(("status ", "position "))
    log.log(logging.DEBUG if quiet else logging.INFO, "%s", line)


class Refused(Exception):
    """A request the server will not carry out; the message is the reason, one line."""


class StageLink:
    """The stage as the page sees it; `start` begins polling, `close` ends everything."""

    def __init__(
        self,
        profile: Profile,
        on_change: Callable[[], None],
        emulated: Any = None,
    ) -> None:
        if not isinstance(profile.stage, SerialStageBlock):
            raise InputError(
                f"stage.kind: zcam live drives a stage on a serial port (or its emulator), got "
                f"the stage of {profile.stage.device_label}"
            )
        self.profile = profile
        self.settings = profile.stage
        self.port = profile.stage.port
        self.name = f"{self.settings.kind}:{self.port}"
        self.on_change = on_change
        self._emulated = emulated
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._owned: OwnedStage | None = None
        self._poll_client: ServiceStage | None = None
        self._thread: threading.Thread | None = None
        self._mode = "sim" if emulated is not None else "connecting"
        self._holder = ""
        self._reading_mm: float | None = None
        self._needs_homing: bool | None = None
        self._firmware = ""
        self._action = ""
        self._target_mm: float | None = None
        self._stopping = False
        self._take_port = emulated is None and is_owned_port(self.port)
        self._retry = True
        self._last: dict[str, Any] = {"ok": True, "text": ""}

    # state

    def reading_mm(self) -> float | None:
        """The last reading (mm), without waiting on the stage; None while unknown."""
        return self._reading_mm

    def snapshot(self) -> dict[str, Any]:
        """What the page shows of the stage."""
        geometry = self.profile.geometry
        low, high = self.settings.soft_limits_mm
        with self._lock:
            reading = self._reading_mm
            return {
                "mode": self._mode,
                "holder": self._holder,
                "port": self.port,
                "firmware": self._firmware,
                "reading_mm": reading,
                "gap_mm": None if reading is None else geometry.gap_mm(reading),
                "homed": None if self._needs_homing is None else not self._needs_homing,
                "action": self._action,
                "target_mm": self._target_mm,
                "last": dict(self._last),
                "soft_limits_mm": [low, high],
                "soft_limits_gap_mm": [geometry.gap_mm(low), geometry.gap_mm(high)],
                "min_safe_gap_mm": geometry.min_safe_gap_mm,
                "home_mm": self.settings.home_reading_mm,
            }

    def _update(self, **changes: Any) -> None:
        with self._lock:
            changed = any(getattr(self, f"_{key}") != value for key, value in changes.items())
            for key, value in changes.items():
                setattr(self, f"_{key}", value)
        if changed:
            self.on_change()

    # polling

    def start(self) -> None:
        """Connect (through the owner, or as the owner) and keep the reading fresh."""
        self._thread = threading.Thread(target=self._poll_loop, name="zcam-live-stage", daemon=True)
        self._thread.start()

    def _poll_loop(self) -> None:
        while not self._closed.is_set():
            if not self._action and self._retry:
                try:
                    self._poll()
                except (StageError, InputError, OSError) as exc:
                    log.warning("stage: %s (Connect on the page tries again)", exc)
                    self._drop_poll_client()
                    self._retry = False
                    self._update(mode="error", last={"ok": False, "text": str(exc)})
            self._wake.wait(POLL_S)
            self._wake.clear()

    def _poll(self) -> None:
        if self._emulated is not None:
            reading = float(self._emulated.position())
            self._update(
                reading_mm=reading,
                needs_homing=bool(self._emulated.needs_homing),
                firmware=self._emulated.firmware,
            )
            return
        if self._owned is not None and self._owned.released.is_set():
            log.info("%s: released on request; Connect on the page takes it again", self.port)
            self._take_port = False
            self._drop_clients()
            self._update(mode="free", holder="", reading_mm=None, needs_homing=None)
            return
        if self._poll_client is None and not self._connect():
            return
        assert self._poll_client is not None
        try:
            status = self._poll_client.status()
        except ServiceLost:
            self._drop_poll_client()
            self._update(mode="connecting", reading_mm=None, needs_homing=None)
            return
        position = status.get("position_mm")
        self._update(
            reading_mm=None if position is None else float(position),
            needs_homing=self._poll_client.needs_homing,
            firmware=self._poll_client.firmware,
        )

    def _connect(self) -> bool:
        """Find the port's owner and reach it, or become the owner; True once connected."""
        owner = holder(self.port) if is_owned_port(self.port) else None
        if owner is None and self._take_port:
            self._become_owner()
            owner = holder(self.port)
        if owner is None:
            self._update(mode="free", holder="", reading_mm=None, needs_homing=None)
            return False
        if not owner.service:
            self._update(mode="held", holder=owner.describe(), reading_mm=None, needs_homing=None)
            return False
        client = ServiceStage(self.settings, owner)
        client.connect()
        self._poll_client = client
        mode = "owner" if self._owned is not None else "service"
        self._update(mode=mode, holder=owner.describe())
        return True

    def _become_owner(self) -> None:
        owned = OwnedStage(stage_driver(self.settings), service=True, on_request=_log_request)
        try:
            owned.connect()
        except PortBusy:
            return  # another command took it first: reached through it next time
        self._owned = owned
        log.info("%s: owned by this process (%s)", self.port, owned.firmware or "unidentified")

    def _drop_poll_client(self) -> None:
        client, self._poll_client = self._poll_client, None
        if client is not None:
            client.close()

    def _drop_clients(self) -> None:
        """Close the session with the owner and, when this process owns the port, the port."""
        self._drop_poll_client()
        owned, self._owned = self._owned, None
        if owned is not None:
            owned.close()

    def connect(self) -> None:
        """The page's Connect: reach the owner again, or take the port if nobody owns it."""
        self._take_port = is_owned_port(self.port) and self._emulated is None
        self._retry = True
        self._wake.set()

    # requests

    def request(self, op: str, value: float | None = None) -> str:
        """Check a motion request and start it; what it will do, or `Refused` with why."""
        with self._lock:
            if self._action:
                raise Refused(f"busy: {self._action}; stop it first")
            mode, reading, needs_homing = self._mode, self._reading_mm, self._needs_homing
        if mode == "held":
            raise Refused(f"the port is held by {self._holder}, which takes only stop from here")
        if mode not in ("owner", "service", "sim"):
            raise Refused(f"not connected to the stage ({mode}): Connect first")
        if op == "home":
            target, action = None, "homing"
            try:
                check_homing_move(self.name, "$H", self.settings)
            except StageError as exc:
                raise Refused(f"home: {exc.detail}") from None
        else:
            if needs_homing:
                raise Refused("the stage is not homed (its position is unknown): Home it first")
            target, what, note = self._target(op, value, reading)
            try:
                check_soft_limits(self.name, "move", target, self.settings.soft_limits_mm)
            except StageError as exc:
                raise Refused(f"{what}: {exc.detail}{note}") from None
            action = f"{what}: moving to {target:.4f} mm"
        with self._lock:
            if self._action:
                raise Refused(f"busy: {self._action}; stop it first")
            self._action, self._target_mm, self._stopping = action, target, False
        self.on_change()
        threading.Thread(target=self._carry_out, args=(op, target), daemon=True).start()
        return action

    def _target(
        self, op: str, value: float | None, reading: float | None
    ) -> tuple[float, str, str]:
        """The stage reading a move goes to, the request in words, and what to add to its
        refusal."""
        if value is None:
            raise Refused(f"{op}: expected a number of mm")
        if op == "move":
            return value, f"move to reading {value:.4f} mm", ""
        if op == "gap":
            target = self.profile.geometry.stage_mm(value)
            what = f"move to gap {value:.4f} mm (stage reading {target:.4f} mm)"
            return target, what, self._gap_note(value)
        if op == "jog":
            if reading is None:
                raise Refused("jog: the stage reading is unknown")
            if not value != 0:
                raise Refused(f"jog: expected a step other than 0 mm, got {value}")
            return reading + value, f"jog {value:+.4f} mm", ""
        raise Refused(f"unknown request {op!r}")

    def _gap_note(self, gap_mm: float) -> str:
        """Why a gap below the safe gap can never be reached (the soft limits keep it)."""
        safe_mm = self.profile.geometry.min_safe_gap_mm
        if gap_mm < safe_mm:
            return (
                f"; the gap {gap_mm:g} mm is below geometry.min_safe_gap_mm ({safe_mm:g} mm), "
                "which the soft limits keep the sensor from"
            )
        return ""

    def _motion_stage(self) -> Any:
        """The stage a request runs on: a fresh session with the owner, or the emulator."""
        if self._emulated is not None:
            return self._emulated
        owner = holder(self.port)
        if owner is None or not owner.service:
            raise StageError(self.port, "request", detail="the port's owner went away")
        client = ServiceStage(self.settings, owner)
        client.connect()
        return client

    def _carry_out(self, op: str, target: float | None) -> None:
        stage: Any = None
        try:
            stage = self._motion_stage()
            if op == "home":
                stage.home()
                result = {"ok": True, "text": "homed"}
            else:
                assert target is not None
                readback = float(stage.move_to(target, 0.0))
                self._update(reading_mm=readback)
                result = {"ok": True, "text": f"at {readback:.4f} mm"}
        except StageStopped as exc:
            result = {"ok": True, "text": f"stopped: {exc.detail}"}
        except (StageError, InputError) as exc:
            stopped = self._stopping and self._emulated is not None
            result = {"ok": stopped, "text": "stopped" if stopped else f"failed: {exc}"}
        finally:
            if isinstance(stage, ServiceStage):
                stage.close()
        self._update(action="", target_mm=None, last=result)
        self._wake.set()

    def stop(self) -> str:
        """Stop the stage through its owner (from any state); where it came to rest."""
        self._stopping = True
        if self._emulated is not None:
            self._emulated.stop()
            position: Any = self._emulated.position()
        else:
            owner = holder(self.port) if is_owned_port(self.port) else None
            if owner is None:
                raise Refused("nothing owns the port: the stage is not moving")
            reply = request_stop(self.port, owner)
            position = (reply.get("result") or {}).get("position_mm")
        text = "stopped" if position is None else f"stopped at {float(position):.4f} mm"
        changes: dict[str, Any] = {"last": {"ok": True, "text": text}}
        if position is not None:
            changes["reading_mm"] = float(position)
        self._update(**changes)
        self._wake.set()
        return text

    def close(self) -> None:
        """Stop a request of the page's still moving the stage, then let the port go."""
        self._closed.set()
        self._wake.set()
        if self._action:
            with contextlib.suppress(Refused, StageError, OSError):
                self.stop()
            deadline = time.monotonic() + 30.0
            while self._action and time.monotonic() < deadline:
                time.sleep(0.05)
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        self._drop_clients()
