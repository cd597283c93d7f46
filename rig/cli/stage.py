"""`zcam stage PROFILE status|home|move MM|stop|unlock|resume|serve|release`: stage bring-up.

Argument parsing and printing only: the work is `zcam.open_stage` and its siblings
(rig.workflows.stage).

A serial port has one owner at a time (DESIGN.md §6). Without a service, each command opens the
port, does one thing and releases it; a controller that resets when its port opens (an
Arduino's GRBL) then loses its homing between commands. `serve` opens the port once and holds
it, printing one line per request, until Ctrl-C (exit 130) or `release` (exit 0); while it runs,
every other `zcam stage PROFILE …` and `zcam acquire PROFILE …` works through it, so homing done
through it survives. A port held by another command (a `move`, an `acquire`) refuses a second
one with one line naming the holder (exit 1); `stop` works through whatever owns the port: the
owner stops the stage decelerating, keeping the position, and its action ends as a Ctrl-C stop
would (a `move` exits 130, an `acquire` stops resumable).

Connecting first asks the controller what state it is in (it may have been left moving, in a
feed hold or in an alarm by an earlier session) and says so in one line; `stop` works from every
state; where the stage's backend offers them, `resume` ends a feed hold (GRBL `~`) and `unlock`
clears an alarm lock without homing (GRBL `$X`: the position is then unverified); a backend
without one refuses it (exit 2) naming the kinds that have it. `move` takes a stage reading in
mm, or a gap with `--gap` (mapped through the profile's geometry), after homing with `--home`;
it gets the same soft-limit check as a plan, before the port is even opened, so a refused move
sends nothing and exits 2. An unhomed stage refuses `move` (and `zcam acquire`) with exit 1, naming `--home` and
what keeps a homing between commands on that rig (`serve` for GRBL; an emulated stage, `port =
"sim"`, starts a fresh emulator that powers up unhomed for every command, so it needs `--home`
every time). Every report names the reading's `reference` (homed since the controller's last
reset, unverified, relative to the carriage at power-up on a stage without homing, or none).
Ctrl-C during a move holds and stops the stage, then exits 130. Results go to stdout (`--json`
for machines); device failures exit 1 with one line on stderr.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from zcam.rig.errors import ExitCode, PortBusy, StageError

if TYPE_CHECKING:
    from zcam.rig.workflows.stage import StageControl


def _control(args: argparse.Namespace) -> StageControl:
    """The profile's stage, unconnected (the devices are imported only when used)."""
    from zcam.rig.workflows.stage import open_stage

    return open_stage(args.profile)


def _print(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for key, value in report.items():
        shown = f"{value:.4f}" if isinstance(value, float) else value
        print(f"{key}: {shown}")


def _status(args: argparse.Namespace) -> int:
    with _control(args) as control:
        status = control.status()
        _print(status.report(needs_homing=status.needs_homing), args.json)
    return 0


def _home(args: argparse.Namespace) -> int:
    with _control(args) as control:
        control.home()
        _print(control.status(float(control.stage.position())).report(), args.json)
    return 0


def _move(args: argparse.Namespace) -> int:
    control = _control(args)
    target_mm = control.target_mm(args.mm, gap=args.gap)
    with control:
        readback_mm = control.move_to(target_mm, home=args.home)
        _print(control.status(readback_mm).report(commanded_mm=target_mm), args.json)
    return 0


def _stop(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.stage import stop_stage

    _print(stop_stage(args.profile), args.json)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.stage import serve_stage

    def say(line: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {line}", flush=True)

    interrupted = serve_stage(args.profile, say, name=args.profile)
    return ExitCode.INTERRUPTED if interrupted else ExitCode.OK


def _release(args: argparse.Namespace) -> int:
    from zcam.rig.workflows.stage import release_stage

    print(release_stage(args.profile))
    return 0


def _unlock(args: argparse.Namespace) -> int:
    with _control(args) as control:
        control.unlock()
        warning = "unlocked without homing: the position is not verified"
        if not control.served:
            warning += (
                f"; it holds for this command only (the next one's connection trusts no "
                f"position it has not seen homed): unlock through zcam stage {args.profile} "
                "serve to move"
            )
        _print(control.status().report(warning=warning), args.json)
    return 0


def _resume(args: argparse.Namespace) -> int:
    with _control(args) as control:
        control.resume()
        _print(control.status().report(), args.json)
    return 0


COMMANDS = (
    ("status", _status, "print firmware, state, position and gap"),
    ("home", _home, "run the homing cycle"),
    ("move", _move, "move to a stage reading (mm) inside the soft limits"),
    ("stop", _stop, "stop motion with deceleration, keeping the position (from any state)"),
    ("unlock", _unlock, "clear an alarm lock without homing (GRBL $X; position unverified)"),
    ("resume", _resume, "end a feed hold (GRBL ~), resuming any interrupted move"),
    ("serve", _serve, "hold the port until Ctrl-C or release; other commands work through it"),
    ("release", _release, "end a running serve, giving the port back"),
)


def spelled_for(profile_arg: str, error: Exception) -> Exception:
    """`error` with the commands it suggests (`zcam stage PROFILE …`) spelled for the profile
    argument the user gave."""
    if isinstance(error, PortBusy):
        return error.with_profile(profile_arg)
    if isinstance(error, StageError) and "PROFILE" in error.detail:
        detail = error.detail.replace("zcam stage PROFILE", f"zcam stage {profile_arg}")
        detail = detail.replace("--profile PROFILE", f"--profile {profile_arg}")
        return type(error)(error.device, error.command, error.reply, detail)
    return error


def _spelled(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    try:
        return func(args)
    except StageError as exc:
        spelled = spelled_for(args.profile, exc)
        if spelled is exc:
            raise
        raise spelled from None


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam stage`."""
    parser = subparsers.add_parser(
        "stage",
        help="bring up the stage: status, home, move, stop, unlock, resume, serve, release",
        description="Talk to the profile's stage (port = 'sim' starts the emulator), or through "
        "the command that owns its port (serve holds it for the others).",
    )
    parser.add_argument("profile", help="bundled profile name or path to a .toml file")
    commands = parser.add_subparsers(
        dest="stage_command",
        required=True,
        metavar="{" + ",".join(name for name, _, _ in COMMANDS) + "}",
    )
    for name, func, text in COMMANDS:
        command = commands.add_parser(name, help=text, description=text)
        if name == "move":
            command.add_argument("mm", type=float, help="target stage reading in mm")
            command.add_argument(
                "--gap", action="store_true", help="MM is a gap, mapped through the geometry"
            )
            command.add_argument("--home", action="store_true", help="home before moving")
        if name not in ("serve", "release"):  # these print request lines / one note
            command.add_argument("--json", action="store_true", help="print JSON")
        command.set_defaults(func=functools.partial(_spelled, func))
