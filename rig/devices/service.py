"""The owner of a stage's port, its control socket, and the client of a port-owning service.

Every process that opens a serial stage owns its port (rig.devices.ownership) through an
`OwnedStage`: the driver, the port's lock, and a control socket (AF_UNIX, served by daemon
threads) through which other commands reach it. Two kinds of owner:

- a command that holds the port for its own work (`zcam stage P move`, `zcam acquire`) takes
  only `stop` (and `hello`) on its socket; any other request is refused naming it (PortBusy);
- the port-owning service (`zcam stage P serve`, `service=True`) takes every Stage request, so
  that `zcam stage P status|home|move|stop|unlock|resume` and `zcam acquire P` in other
  terminals all work through the one open port: homing survives between commands even on a
  controller that resets whenever its port opens (an Arduino's GRBL). Between requests it lets
  the driver read what the controller sends unasked (`watch`), so a reset (a brown-out, a DTR
  toggle) unhomes the stage at once, not at the next request.

Protocol: one JSON object per line each way. A request is `{"op": NAME, "args": [...],
"from": COMMAND LINE}`; a reply is `{"ok": true, "result": …, "state": {…}}` or `{"ok": false,
"error": {"type": CLASS, "device", "command", "reply", "detail"}}`, `state` being what the
client shows (needs_homing, reference, found_state, state_note, firmware). Requests from one connection (a
session) run one at a time, and the service runs one request at a time across sessions, except
`stop`, which goes straight to the driver from any state: the driver's feed hold is a real-time
byte that its short raw-write lock lets out while another thread waits for a reply
(rig.devices.transport), and its wait loops notice the stop within one read slice (0.05 s).

A stop from another command ends the current action cleanly: the owner's driver stops (GRBL:
feed hold, then the driver's stop sequence; Zaber: `stop`), and every session open before the
stop is cancelled: the request in flight and any later move or homing of that session raise
`StageStopped` (exit 130, as a Ctrl-C stop; the engine ends the run as an interrupted one, which
`--resume` continues). The stopping command's own session is not cancelled, nor are later ones.

`ServiceStage` is the client: a Stage over the socket, which checks soft limits and the homing
move against its own profile before anything is sent (the service's driver checks them again),
and refuses a service whose stage settings differ from its profile. A service that dies
mid-request gives `ServiceLost`, one line that says what to do.

The socket trusts nobody but its own user (DESIGN.md §6a, the threat model): it lives in the
private runtime folder (rig.devices.ownership) with mode 0600, the owner refuses a connection
whose peer (SO_PEERCRED) is another user, and the client refuses an owner that is another
user's. Every request is validated before it runs: a line is at most `REQUEST_MAX_BYTES`, the
op one of the known ones with exactly its arguments, a move's target a finite reading and its
settle time the profile's `Seconds` (`config.base`, as `plan.settle_s`). A settle is the
owner's own interruptible wait (the driver settles for 0 s): a stop ends it at once, and it
holds only the motion lock, so that `status` is answered meanwhile.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import struct
import threading
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from zcam.config.base import Finite, Seconds, Text
from zcam.config.errors import InputError, printable
from zcam.config.stage import Capability, SerialStageBlock, lacks, stage_backend
from zcam.rig import errors
from zcam.rig.devices.ownership import Holder, PortLock, command_line, holder
from zcam.rig.devices.stage import check_homing_move, check_soft_limits
from zcam.rig.errors import PortBusy, RigError, ServiceLost, StageError, StageStopped

log = logging.getLogger(__name__)

MOTION_OPS = ("move_to", "home", "unlock", "resume")
"""Requests that a stop cancels (in flight, and later ones from a cancelled session)."""
SERVICE_OPS = (*MOTION_OPS, "status", "position", "emergency_stop", "release")
STOP_WAIT_S = 120.0
"""The longest the owner waits for a stop sequence to finish (a GRBL hold is bounded by v/a)."""
STOP_REPLY_WAIT_S = 5.0
"""The longest an owner that is closing waits to send the reply of a stop it has done."""
_ACCEPT_POLL_S = 0.2
REQUEST_MAX_BYTES = 1 << 16
"""The longest request line the owner reads (a request is a few hundred bytes); a longer one
is refused as soon as it passes this, and read past, a cap at a time, never buffered."""
REPLY_MAX_BYTES = 1 << 22
"""The longest reply line a client reads (a `hello` carries the stage settings)."""
_REFUSAL_DRAIN_S = 1.0
_UCRED = struct.Struct("3i")
"""struct ucred of SO_PEERCRED: pid, uid, gid."""


class _Request(BaseModel):
    """A request line: `op`, its `args` and who sent it (`from`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    op: Text
    args: list[Any] = []
    from_: Text = Field("", alias="from")


class _Move(BaseModel):
    """The arguments of `move_to`, validated with the profile's own types."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target_mm: Finite
    settle_s: Seconds


def peer_uid(conn: socket.socket) -> int | None:
    """The user id of the process at the other end of an AF_UNIX connection (None where the
    platform cannot say: no SO_PEERCRED)."""
    option = getattr(socket, "SO_PEERCRED", None)
    if option is None:
        return None
    _, uid, _ = _UCRED.unpack(conn.getsockopt(socket.SOL_SOCKET, option, _UCRED.size))
    return int(uid)


def _other_user(conn: socket.socket) -> int | None:
    """The peer's uid when it is not this process's user, else None."""
    uid = peer_uid(conn)
    return uid if uid is not None and uid != os.geteuid() else None


def _send(conn: socket.socket, message: dict[str, Any]) -> None:
    conn.sendall(json.dumps(message).encode() + b"\n")


class _LineTooLong(ValueError):
    """A request line longer than `REQUEST_MAX_BYTES`."""


def _receive(stream: Any, limit: int) -> dict[str, Any] | None:
    """The next JSON object of `stream`, None at its end; `_LineTooLong` for a line longer than
    `limit` bytes (the rest of it is left unread), ValueError for one that is not a JSON
    object."""
    line = stream.readline(limit + 1)
    if not line:
        return None
    if len(line) > limit:
        raise _LineTooLong(f"a line longer than {limit} bytes")
    message: Any = json.loads(line)
    if not isinstance(message, dict):
        raise ValueError("expected a JSON object")
    return message


def _skip_line(stream: Any) -> bool:
    """Read past the end of the current line, `REQUEST_MAX_BYTES` at a time; False at the end
    of the stream."""
    while chunk := stream.readline(REQUEST_MAX_BYTES):
        if chunk.endswith(b"\n"):
            return True
    return False


def _request(message: dict[str, Any]) -> tuple[str, tuple[Any, ...], str]:
    """(op, validated args, requester) of a request, or InputError naming what is wrong."""
    try:
        request = _Request.model_validate(message)
        op = request.op
        if op == "move_to":
            if len(request.args) != 2:
                raise InputError("move_to: expected 2 arguments (target_mm, settle_s)")
            move = _Move(target_mm=request.args[0], settle_s=request.args[1])
            return op, (move.target_mm, move.settle_s), request.from_
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"])
        raise InputError(f"request: {where}: {error['msg']}") from None
    if op not in ("hello", "stop", *SERVICE_OPS):
        raise InputError(f"request: op: unknown {op[:40]!r}")
    if request.args:
        raise InputError(f"{op}: takes no arguments")
    return op, (), request.from_


def _error_reply(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, RigError):
        fields = {"device": exc.device, "command": exc.command, "reply": exc.reply}
        return {"type": exc.__class__.__name__, **fields, "detail": exc.detail or str(exc)}
    return {"type": exc.__class__.__name__, "detail": str(exc)}


def _raise_error(error: dict[str, Any], port: str) -> None:
    """Raise the error a service replied with, as its own type where it is a rig error."""
    kind = error.get("type", "")
    detail = str(error.get("detail", ""))
    if kind == "InputError":
        raise InputError(detail)
    cls = getattr(errors, kind, None)
    if kind == "PortBusy":
        raise StageError(port, "request", detail=detail)
    if isinstance(cls, type) and issubclass(cls, StageError):
        raise cls(
            str(error.get("device", port)),
            str(error.get("command", "")),
            str(error.get("reply", "")),
            detail,
        )
    raise StageError(port, "request", detail=f"the service failed: {kind}: {detail}")


class _Session:
    """One connection to the owner; a stop cancels the sessions open before it."""

    def __init__(self, generation: int) -> None:
        self.generation = generation


class OwnedStage:
    """A stage driver on a serial port that this process owns: the lock, the control socket
    and, after a stop from another command, `StageStopped` for the action it ended."""

    def __init__(
        self,
        driver: Any,
        *,
        service: bool = False,
        on_request: Callable[[str], None] | None = None,
    ) -> None:
        self.driver = driver
        self.settings: SerialStageBlock = driver.settings
        self.name: str = driver.name
        self.soft_limits_mm: tuple[float, float] = driver.soft_limits_mm
        self.lock = PortLock(driver.port, service=service)
        self.service = service
        self.on_request = on_request or (lambda line: None)
        self.released = threading.Event()
        self._generation = 0
        self._gate = threading.Lock()
        self._busy = threading.Lock()  # the port: one request's traffic at a time
        self._motion = threading.Lock()  # a move and its settle, one at a time
        self._stop_signal = threading.Condition()
        self._stop_done = threading.Event()
        self._stop_done.set()
        self._stop_replied = threading.Event()  # a stop's reply is sent before the owner exits
        self._stop_replied.set()
        self._stopped_by = ""
        self._stopped_at_mm: float | None = None
        self._local = _Session(0)
        self._listener: socket.socket | None = None
        self._connections: set[socket.socket] = set()

    # the Stage protocol, for this process's own use

    @property
    def firmware(self) -> str:
        return str(self.driver.firmware)

    @property
    def needs_homing(self) -> bool:
        return bool(self.driver.needs_homing)

    @property
    def reference(self) -> str:
        return str(getattr(self.driver, "reference", ""))

    @property
    def found_state(self) -> str:
        return str(getattr(self.driver, "found_state", ""))

    @property
    def state_note(self) -> str:
        return str(getattr(self.driver, "state_note", ""))

    @property
    def identified(self) -> bool:
        return bool(getattr(self.driver, "identified", True))

    def __enter__(self) -> OwnedStage:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        """Take the port (PortBusy naming its holder), serve the socket, connect the driver."""
        self.lock.acquire()
        try:
            self._serve()
            self.driver.connect()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop serving (stopping the stage first if a request is moving it), close the
        driver and give the port back. Safe to call twice."""
        if self._listener is not None and (self._busy.locked() or self._motion.locked()):
            with contextlib.suppress(StageError):
                self.remote_stop("the service, shutting down")
        self._stop_replied.wait(STOP_REPLY_WAIT_S)
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.close()
            with contextlib.suppress(OSError):
                os.unlink(self.lock.socket)
        for conn in list(self._connections):
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        try:
            self.driver.close()
        finally:
            self.lock.release()

    def home(self) -> None:
        self._guarded(self._local, "home", self.driver.home)

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        with self._motion:
            reached = self._guarded(self._local, "move", lambda: self.driver.move_to(position_mm))
            self._settle(self._local, settle_s)
        return float(reached)

    def unlock(self) -> None:
        self._guarded(self._local, "unlock", self._driver_op("unlock"))

    def resume(self) -> str:
        return str(self._guarded(self._local, "resume", self._driver_op("resume")))

    def position(self) -> float:
        return float(self.driver.position())

    def stop(self) -> None:
        """Stop from this process (Ctrl-C, the engine's teardown)."""
        self._stop_done.wait(STOP_WAIT_S)
        self.driver.stop()

    def emergency_stop(self) -> None:
        self.driver.emergency_stop()

    def watch(self) -> bool:
        """Between requests, let the driver read what the controller sent unasked (a reset's
        banner marks the stage unhomed at once, not at the next request); True when the stage
        lost its reference meanwhile."""
        if not stage_backend(self.settings.kind).offers(Capability.NOTICE_UNASKED):
            return False
        if not self._busy.acquire(blocking=False):
            return False
        try:
            return bool(self.driver.notice_unasked())
        finally:
            self._busy.release()

    def _driver_op(self, name: str) -> Callable[[], Any]:
        """The driver's method for a capability its backend offers, else its refusal."""
        kind = self.settings.kind
        capability = Capability(name) if name in set(Capability) else None
        if capability is not None and not stage_backend(kind).offers(capability):

            def refuse() -> None:
                raise lacks(kind, capability)

            return refuse
        method: Callable[[], Any] = getattr(self.driver, name)
        return method

    # stops from other commands

    def _guarded(self, session: _Session, command: str, action: Callable[[], Any]) -> Any:
        """Run a motion request of `session`; StageStopped when a stop cancelled it."""
        self._check_session(session, command)
        try:
            return action()
        except StageError as exc:
            if session.generation == self._generation:
                raise
            self._stop_done.wait(STOP_WAIT_S)
            raise self._stopped(command) from exc

    def _settle(self, session: _Session, settle_s: float) -> None:
        """Wait `settle_s` after a move; a stop from another command ends the wait at once
        (StageStopped), and Ctrl-C interrupts it."""
        with self._stop_signal:
            self._stop_signal.wait_for(
                lambda: session.generation != self._generation, timeout=settle_s
            )
        self._check_session(session, "move")

    def _check_session(self, session: _Session, command: str) -> None:
        if session.generation != self._generation:
            raise self._stopped(command)

    def _stopped(self, command: str) -> StageStopped:
        at = "" if self._stopped_at_mm is None else f" at {self._stopped_at_mm:.4f} mm"
        return StageStopped(self.name, command, detail=f"stopped by {self._stopped_by}{at}")

    def remote_stop(self, requester: str, session: _Session | None = None) -> dict[str, Any]:
        """Stop the stage for another command: cancel every session but the requester's,
        run the driver's stop sequence, and report where the stage came to rest."""
        with self._gate:
            self._stop_done.clear()
            self._generation += 1
            if session is not None:
                session.generation = self._generation
            self._stopped_by = requester or "another command"
            self._stopped_at_mm = None
        with self._stop_signal:
            self._stop_signal.notify_all()
        try:
            self.driver.stop()
            try:
                position_mm: float | None = float(self.driver.position())
            except StageError:
                position_mm = None
            self._stopped_at_mm = position_mm
        finally:
            self._stop_done.set()
        return {"position_mm": position_mm}

    # the control socket

    def _serve(self) -> None:
        path = self.lock.socket
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # left by a killed owner: the port's lock is ours now
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(path))
        os.chmod(path, 0o600)
        listener.listen(8)
        listener.settimeout(_ACCEPT_POLL_S)
        self._listener = listener
        threading.Thread(target=self._accept, name=f"zcam-owner {path}", daemon=True).start()

    def _accept(self) -> None:
        while (listener := self._listener) is not None:
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            if (uid := _other_user(conn)) is not None:
                threading.Thread(target=self._refuse_user, args=(conn, uid), daemon=True).start()
                continue
            self._connections.add(conn)
            thread = threading.Thread(target=self._handle, args=(conn,), daemon=True)
            thread.start()

    def _refuse_user(self, conn: socket.socket, uid: int) -> None:
        """Answer another user's connection with a refusal, and close it."""
        detail = (
            f"refused a connection from uid {uid}: the owner of {self.driver.port} takes "
            f"requests only from its own user (uid {os.geteuid()})"
        )
        log.warning("%s", detail)
        with contextlib.suppress(OSError), conn:
            _send(conn, {"ok": False, "error": {"type": "PermissionError", "detail": detail}})
            conn.shutdown(socket.SHUT_WR)
            conn.settimeout(_REFUSAL_DRAIN_S)
            # Read what it sent meanwhile: closing on unread bytes resets the connection,
            # which would hide the refusal from it.
            conn.recv(REQUEST_MAX_BYTES)

    def _handle(self, conn: socket.socket) -> None:
        session = _Session(self._generation)
        try:
            with conn, conn.makefile("rb") as stream:
                while True:
                    try:
                        message = _receive(stream, REQUEST_MAX_BYTES)
                        if message is None:
                            return
                        op, args, requester = _request(message)
                    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
                        error = (
                            exc if isinstance(exc, InputError) else InputError(f"request: {exc}")
                        )
                        _send(conn, {"ok": False, "error": _error_reply(error)})
                        if isinstance(exc, _LineTooLong) and not _skip_line(stream):
                            return
                        continue
                    stopping = op == "stop"
                    if stopping:
                        self._stop_replied.clear()
                    try:
                        reply = self._reply(session, op, args, requester)
                        _send(conn, reply)
                    finally:
                        if stopping:
                            self._stop_replied.set()
                    if op == "release" and reply["ok"]:
                        self.released.set()  # after the reply: the service then exits
        except OSError:
            return
        finally:
            self._connections.discard(conn)

    def _reply(
        self, session: _Session, op: str, args: tuple[Any, ...], requester: str
    ) -> dict[str, Any]:
        try:
            if op == "hello":
                result: Any = self._hello()
            elif op == "stop":
                self.on_request(printable(f"stop (from {requester})"))
                result = self.remote_stop(requester, session)
            elif not self.service or op not in SERVICE_OPS:
                owner = holder(self.driver.port)
                raise PortBusy(self.driver.port, owner.describe() if owner else "this process")
            else:
                self.on_request(printable(" ".join([op, *map(str, args), f"(from {requester})"])))
                result = self._service_op(session, op, args)
        except Exception as exc:
            return {"ok": False, "error": _error_reply(exc), "state": self._state()}
        return {"ok": True, "result": result, "state": self._state()}

    def _service_op(self, session: _Session, op: str, args: tuple[Any, ...]) -> Any:
        if op == "move_to":
            target_mm, settle_s = args
            check_soft_limits(self.name, "move", target_mm, self.soft_limits_mm)
            with self._motion:
                with self._busy:
                    reached = self._guarded(session, "move", lambda: self.driver.move_to(target_mm))
                self._settle(session, settle_s)
            return float(reached)
        if op in MOTION_OPS:
            with self._motion, self._busy:
                return self._guarded(session, op, self._driver_op(op))
        with self._busy:
            return self._port_op(op)

    def _port_op(self, op: str) -> Any:
        if op == "position":
            return float(self.driver.position())
        if op == "status":
            try:
                return {"position_mm": float(self.driver.position())}
            except StageError as exc:
                if self.identified:
                    raise
                return {"position_mm": None, "note": str(exc)}
        if op == "emergency_stop":
            return self.driver.emergency_stop()
        return None  # release: `released` is set once the reply is sent

    def _hello(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "service": self.service,
            "pid": os.getpid(),
            "settings": self.settings.model_dump(mode="json"),
        }

    def _state(self) -> dict[str, Any]:
        return {
            "needs_homing": self.needs_homing,
            "reference": self.reference,
            "found_state": self.found_state,
            "state_note": self.state_note,
            "firmware": self.firmware,
            "identified": self.identified,
        }


class _Client:
    """One connection (session) to a port's owner."""

    def __init__(self, owner: Holder, port: str) -> None:
        self.owner = owner
        self.port = port
        self._sock: socket.socket | None = None
        self._stream: Any = None

    def request(self, op: str, *args: Any) -> dict[str, Any]:
        """Send one request and wait for its reply (ServiceLost when the owner goes away)."""
        if self._sock is None:
            self._open()
        assert self._sock is not None
        try:
            requester = f'"{command_line()}" (pid {os.getpid()})'
            _send(self._sock, {"op": op, "args": list(args), "from": requester})
            reply = _receive(self._stream, REPLY_MAX_BYTES)
        except (OSError, ValueError) as exc:
            self.close()
            raise self._lost(op) from exc
        except BaseException:
            self.close()  # interrupted mid-request: its reply is stale
            raise
        if reply is None:
            self.close()
            raise self._lost(op)
        return reply

    def _open(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.connect(self.owner.socket)
        except OSError as exc:
            sock.close()
            raise ServiceLost(
                self.port,
                "connect",
                detail=f"held by {self.owner.describe()}, but its control socket "
                f"{self.owner.socket} does not answer ({exc.strerror})",
            ) from None
        if (uid := _other_user(sock)) is not None:
            sock.close()
            raise StageError(
                self.port,
                "connect",
                detail=f"the control socket {self.owner.socket} is served by uid {uid}, not by "
                f"you (uid {os.geteuid()}); refused: another user's process must not take "
                "your stage's commands",
            )
        self._sock, self._stream = sock, sock.makefile("rb")

    def _lost(self, op: str) -> ServiceLost:
        return ServiceLost(
            self.port,
            op,
            detail=f"the owner {self.owner.describe()} went away during {op!r}; the stage may "
            "not have finished: check it with zcam stage PROFILE status (which opens the port "
            "itself now)",
        )

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                self._stream.close()
                sock.close()


def _request_once(port: str, owner: Holder, op: str) -> dict[str, Any]:
    """One request to the port's owner on a connection of its own; its reply, or its error
    raised."""
    client = _Client(owner, port)
    try:
        reply = client.request(op)
    finally:
        client.close()
    if not reply.get("ok"):
        _raise_error(reply.get("error", {}), port)
    return reply


def request_stop(port: str, owner: Holder) -> dict[str, Any]:
    """Stop the stage through the port's owner; the owner's reply (`result`, `state`)."""
    return _request_once(port, owner, "stop")


def request_release(port: str, owner: Holder) -> None:
    """Ask a port-owning service to give its port back and exit."""
    _request_once(port, owner, "release")


class ServiceStage:
    """A Stage served by `zcam stage PROFILE serve` in another process."""

    served = True

    def __init__(self, settings: SerialStageBlock, owner: Holder) -> None:
        self.settings = settings
        self.port = settings.port
        self.owner = owner
        self.name = f"{settings.kind}:{settings.port} (service pid {owner.pid})"
        self.soft_limits_mm = settings.soft_limits_mm
        self.found_state = ""
        self.state_note = ""
        self.identified = True
        self._needs_homing = False
        self.reference = ""
        self._firmware = ""
        self._client = _Client(owner, settings.port)

    @property
    def firmware(self) -> str:
        return self._firmware

    @property
    def needs_homing(self) -> bool:
        return self._needs_homing

    def __enter__(self) -> ServiceStage:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, op: str, *args: Any) -> Any:
        reply = self._client.request(op, *args)
        state = reply.get("state") or {}
        self._needs_homing = bool(state.get("needs_homing", self._needs_homing))
        self.reference = str(state.get("reference", self.reference))
        self.found_state = str(state.get("found_state", self.found_state))
        self.state_note = str(state.get("state_note", self.state_note))
        self._firmware = str(state.get("firmware", self._firmware))
        self.identified = bool(state.get("identified", True))
        if not reply.get("ok"):
            _raise_error(reply.get("error", {}), self.port)
        return reply.get("result")

    def connect(self) -> None:
        """Open a session and check that the service runs this profile's stage."""
        hello = self._call("hello")
        theirs = hello.get("settings", {})
        ours = self.settings.model_dump(mode="json")
        differ = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
        if differ:
            self.close()
            raise InputError(
                f"stage.{differ[0]}: the service on {self.port} ({self.owner.describe()}) runs "
                f"with other stage settings ({', '.join(differ)} differ); serve this profile, "
                "or use the profile it serves"
            )
        self.name = f"{hello.get('name', self.name)} (service pid {self.owner.pid})"

    def close(self) -> None:
        self._client.close()

    def home(self) -> None:
        check_homing_move(self.name, "$H", self.settings)
        self._call("home")

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        check_soft_limits(self.name, "move", position_mm, self.soft_limits_mm)
        return float(self._call("move_to", position_mm, settle_s))

    def position(self) -> float:
        return float(self._call("position"))

    def status(self) -> dict[str, Any]:
        """The service's reading (None while it cannot say) and a note."""
        result: dict[str, Any] = self._call("status")
        return result

    def unlock(self) -> None:
        self._call("unlock")

    def resume(self) -> str:
        return str(self._call("resume"))

    def stop(self) -> None:
        """Stop through the service, on a connection of its own (this session may be waiting
        for a reply)."""
        request_stop(self.port, self.owner)

    def emergency_stop(self) -> None:
        self._call("emergency_stop")


def service_stage(settings: SerialStageBlock) -> ServiceStage | None:
    """The service that owns this stage's port, or None when none does (PortBusy when an
    owner that is not a service holds it)."""
    owner = holder(settings.port)
    if owner is None:
        return None
    if not owner.service:
        raise PortBusy(settings.port, owner.describe())
    return ServiceStage(settings, owner)
