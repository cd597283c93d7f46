"""The page's server: a Starlette app on uvicorn, for one user on this machine.

Security (as Jupyter's server does it). It listens on 127.0.0.1 unless told otherwise, and every
request must carry the session's random token: the page and its files in the query
(`?token=…`, as in the printed address), the page's API calls in an `X-Zcam-Token` header, the
WebSocket in its query. A request without it, or with another one, gets 403 and nothing else.
No response allows cross-origin use (no CORS headers), a request that says where it comes
from (`Origin`) must come from the page's own address, and a WebSocket must say so; on a
loopback address the `Host` header must name it too (a DNS-rebinding page cannot borrow the
server). Responses are not cached, not framed, and send no referrer (the token is in the URL).

Routes, all behind the guard:

    GET  /               the page (static/index.html with the token in its links)
    GET  /static/…       its script and style sheet
    GET  /api/state      the session's state (JSON)
    POST /api/stage      {"op": home|jog|move|gap|stop|connect, "value": mm}
    POST /api/camera     {"exposure_s": s, "gain": g}
    POST /api/run        {"op": follow, "path": RUN} | {"op": live} | {"op": stop}
    WS   /ws             state (text) and frames (binary) to the page; from the page, acks of
                         painted frames and the size of its view

A request the session refuses (`Refused`, or an `InputError` for a value outside the profile's
range) gets 409 or 400 with `{"ok": false, "error": REASON}`, which the page shows; one it
carries out gets `{"ok": true, "text": …}`. The endpoints run the session's calls in a worker
thread, so a slow device never holds the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import secrets
import socket
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import Any
from urllib.parse import parse_qs

import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, MutableHeaders
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from zcam.config.errors import InputError
from zcam.rig.errors import RigError
from zcam.rig.live.feed import View
from zcam.rig.live.session import LiveSession
from zcam.rig.live.stage import Refused

log = logging.getLogger(__name__)

TOKEN_HEADER = "x-zcam-token"
STATIC = resources.files("zcam.rig.live") / "static"
SECURITY_HEADERS = {
    "cache-control": "no-store",
    "x-frame-options": "DENY",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "content-security-policy": "default-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'",
}


def new_token() -> str:
    """A fresh random token (48 hex digits)."""
    return secrets.token_hex(24)


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address (127.0.0.1, ::1) or localhost."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Guard:
    """ASGI middleware: the token, the origin and the host of every request (module docstring)."""

    def __init__(self, app: ASGIApp, token: str, hosts: frozenset[str] | None) -> None:
        self.app = app
        self.token = token
        self.hosts = hosts

    def refusal(self, scope: Scope) -> str:
        """Why a request is refused, or "" when it may go on."""
        headers = Headers(scope=scope)
        host = headers.get("host", "")
        if self.hosts is not None and host not in self.hosts:
            return f"host {host!r} is not this server's address"
        origin = headers.get("origin")
        if origin is not None and origin != f"http://{host}":
            return f"cross-origin request from {origin!r}"
        if scope["type"] == "websocket" and origin is None:
            return "a WebSocket must say where it comes from (Origin)"
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        given = headers.get(TOKEN_HEADER) or (query.get("token") or [""])[0]
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            return "this server needs the token of the address zcam live printed"
        return ""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        reason = self.refusal(scope)
        if reason and scope["type"] == "websocket":
            await receive()  # websocket.connect; a close before accept is a 403
            await send({"type": "websocket.close", "code": 1008, "reason": reason})
            return
        if reason:
            response = PlainTextResponse(f"403 Forbidden: {reason}\n", status_code=403)
            await self._secured(response)(scope, receive, send)
            return
        await self.app(scope, receive, self._with_headers(send))

    @staticmethod
    def _secured(response: Response) -> Response:
        response.headers.update(SECURITY_HEADERS)
        return response

    @staticmethod
    def _with_headers(send: Send) -> Send:
        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                MutableHeaders(scope=message).update(SECURITY_HEADERS)
            await send(message)

        return sending


def _reply(call: Callable[[], str]) -> Callable[[], Awaitable[JSONResponse]]:
    async def run() -> JSONResponse:
        try:
            text = await run_in_threadpool(call)
        except Refused as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=409)
        except InputError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=400)
        except RigError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=409)
        return JSONResponse({"ok": True, "text": text})

    return run


async def _body(request: Request) -> dict[str, Any]:
    try:
        body = await request.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        raise InputError("request: expected a JSON object")
    return body


def create_app(session: LiveSession, token: str, hosts: frozenset[str] | None) -> ASGIApp:
    """The page's ASGI app for `session`, behind the guard."""
    page = (STATIC / "index.html").read_text(encoding="utf-8").replace("{{token}}", token)

    async def index(request: Request) -> HTMLResponse:
        return HTMLResponse(page)

    async def state(request: Request) -> JSONResponse:
        return JSONResponse(await run_in_threadpool(session.snapshot))

    async def guarded(request: Request, call: Callable[[dict[str, Any]], str]) -> JSONResponse:
        try:
            body = await _body(request)
        except InputError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, status_code=400)
        return await _reply(lambda: call(body))()

    async def stage(request: Request) -> JSONResponse:
        return await guarded(
            request, lambda body: session.stage_request(str(body.get("op")), body.get("value"))
        )

    async def camera(request: Request) -> JSONResponse:
        return await guarded(
            request, lambda body: session.set_camera(body.get("exposure_s"), body.get("gain"))
        )

    def run_request(body: dict[str, Any]) -> str:
        op = body.get("op")
        if op == "follow":
            return session.follow(str(body.get("path", "")))
        if op == "live":
            return session.leave_run()
        if op == "stop":
            return session.stage_request("stop")
        raise Refused(f"run: unknown request {op!r}")

    async def run(request: Request) -> JSONResponse:
        return await guarded(request, run_request)

    async def frames(websocket: WebSocket) -> None:
        await websocket.accept()
        await _stream(session, websocket)

    app = Starlette(
        routes=[
            Route("/", index),
            Route("/api/state", state),
            Route("/api/stage", stage, methods=["POST"]),
            Route("/api/camera", camera, methods=["POST"]),
            Route("/api/run", run, methods=["POST"]),
            WebSocketRoute("/ws", frames),
            Mount("/static", StaticFiles(directory=str(STATIC)), name="static"),
        ]
    )
    return Guard(app, token, hosts)


def _view(message: dict[str, Any]) -> View | None:
    view = message.get("view")
    if not isinstance(view, dict):
        return None
    try:
        rows = min(4096, max(16, int(view.get("max_rows", 480))))
        cols = min(4096, max(16, int(view.get("max_cols", 640))))
    except (TypeError, ValueError):
        return None
    contrast = "full" if view.get("contrast") == "full" else "auto"
    return View(rows, cols, contrast)


async def _stream(session: LiveSession, websocket: WebSocket) -> None:
    """Send the page the state whenever it changes and the frames as its credit allows;
    take its acks and its view."""
    feed = session.feed
    subscriber = feed.subscribe(asyncio.get_running_loop())

    async def receive() -> None:
        while True:
            text = await websocket.receive_text()
            with contextlib.suppress(ValueError):
                message = json.loads(text)
                if isinstance(message, dict):
                    if "ack" in message:
                        feed.acknowledge(subscriber)
                    if (view := _view(message)) is not None:
                        feed.view = view

    receiver = asyncio.create_task(receive())
    try:
        while not receiver.done():
            subscriber.wake.clear()
            if feed.take_state(subscriber):
                await websocket.send_text(await run_in_threadpool(_state_message, session))
            if (message := feed.take(subscriber)) is not None:
                await websocket.send_bytes(message.data)
                continue
            waiter = asyncio.ensure_future(subscriber.wake.wait())
            await asyncio.wait({waiter, receiver}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    finally:
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await receiver  # its end (a disconnect, or this cancel) is not news
        feed.unsubscribe(subscriber)


def _state_message(session: LiveSession) -> str:
    """The session's state as the page's JSON message (an error in it is logged and shown)."""
    try:
        return json.dumps({"type": "state", "state": session.snapshot()})
    except Exception as exc:
        log.exception("could not describe the session's state")
        return json.dumps({"type": "error", "error": f"{exc.__class__.__name__}: {exc}"})


def listening_socket(host: str, port: int) -> socket.socket:
    """A socket listening on (host, port) (port 0: any free one); OSError when it is taken."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(64)
    return sock


def page_address(sock: socket.socket, host: str, token: str) -> str:
    """The address the user opens: `http://HOST:PORT/?token=TOKEN`."""
    port = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/?token={token}"


def allowed_hosts(sock: socket.socket, host: str) -> frozenset[str] | None:
    """The `Host` values a loopback server answers (None elsewhere: any, with the token)."""
    if not is_loopback(host):
        return None
    port = sock.getsockname()[1]
    return frozenset({f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"})


def make_server(session: LiveSession, sock: socket.socket, token: str, host: str) -> uvicorn.Server:
    """The uvicorn server of the page on `sock` (not yet running)."""
    app = create_app(session, token, allowed_hosts(sock, host))
    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        lifespan="off",
        ws="websockets-sansio",
        ws_per_message_deflate=False,  # compressing each frame took longer than sending it
        timeout_graceful_shutdown=2,
    )
    return uvicorn.Server(config)


def serve(session: LiveSession, sock: socket.socket, token: str, host: str) -> None:
    """Serve the page on `sock` until SIGINT or SIGTERM (re-raised here once the server has
    shut down, as uvicorn does)."""
    make_server(session, sock, token, host).run(sockets=[sock])
