"""`zcam live PROFILE [--follow RUN]`: a local bring-up page in the browser.

Serves one page showing the camera's frames (saturation, full-depth histogram, min/mean/max,
frame rate), the point source's centroid, width and peak over the stage's gap, the stage
(reading, gap, homed, the soft limits; home, jog, move to a reading or a gap, stop) and the
camera's exposure and gain, or a run that `zcam acquire` is writing (`--follow RUN`, or from
the page), frame by frame, with its progress, the time left and stop. It prints the page's
address, with its random token, on stdout and opens nothing itself; Ctrl-C (or SIGTERM) ends
it, stopping a move it started and giving the port back (130).

The stage is reached through the port's owner, as every `zcam stage` command reaches it
(`zcam stage PROFILE serve`, or an `acquire`, which takes only stop); when nobody owns the
port, `zcam live` owns it and serves the other commands as `serve` does. Every motion request
gets the soft-limit and homing checks of `zcam stage`. It listens on 127.0.0.1; `--host`
listens elsewhere, with a warning (the token still guards every request). Needs the `live`
extra: pip install 'zcam[live]'.
"""

from __future__ import annotations

import argparse
import signal
import sys
import warnings
from pathlib import Path

from zcam.rig.errors import ExitCode

LIVE_EXTRA = (
    "zcam live needs the live extra: pip install 'zcam[live]' (starlette, uvicorn, websockets)"
)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _command(args: argparse.Namespace) -> int:
    try:
        from zcam.rig.live.server import (
            is_loopback,
            listening_socket,
            new_token,
            page_address,
            serve,
        )
    except ImportError as exc:
        print(f"zcam: {LIVE_EXTRA} ({exc})", file=sys.stderr)
        return int(ExitCode.FAILURE)
    from zcam.config.errors import InputError
    from zcam.config.profile import load_profile
    from zcam.rig.live.session import LiveSession

    profile = load_profile(args.profile)
    session = LiveSession(profile, args.profile, max_fps=args.max_fps)
    if not is_loopback(args.host):
        warnings.warn(
            f"--host {args.host}: the page is reachable from other machines; anyone with its "
            "address (and token) can move the stage",
            stacklevel=1,
        )
    try:
        sock = listening_socket(args.host, args.port)
    except OSError as exc:
        raise InputError(
            f"--host {args.host} --port {args.port}: cannot listen there ({exc.strerror}); "
            "choose another port (--port 0 takes any free one)"
        ) from None
    token = new_token()
    previous = signal.signal(signal.SIGTERM, _interrupt)  # as Ctrl-C: stop, then let go
    try:
        session.open(Path(args.follow) if args.follow else None)
        print(page_address(sock, args.host, token), flush=True)
        serve(session, sock, token, args.host)
    finally:
        session.close()
        sock.close()
        signal.signal(signal.SIGTERM, previous)
    return int(ExitCode.OK)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam live`."""
    parser = subparsers.add_parser(
        "live",
        help="a local page in the browser: live frames, point source, stage, camera, a run",
        description=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("profile", help="bundled profile name or path to a .toml file")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    parser.add_argument(
        "--port", type=int, default=8765, help="port to listen on (8765; 0: any free one)"
    )
    parser.add_argument("--follow", metavar="RUN", help="start by following this run folder")
    parser.add_argument(
        "--max-fps",
        type=_positive,
        default=30.0,
        help="the most frames a second the camera is captured at for the page (30)",
    )
    parser.set_defaults(func=_command)
