"""`zcam stage PROFILE status|home|move MM|stop|unlock|resume|serve|release`: stage bring-up.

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
state, `resume` ends a feed hold (`~`) and `unlock` clears a GRBL alarm lock without homing
(`$X`: the position is then unverified). `move` takes a stage reading in mm, or a gap with
`--gap` (mapped through the profile's geometry), after homing with `--home`; it gets the same
soft-limit check as a plan, before the port is even opened, so a refused move sends nothing and
exits 2. An unhomed stage refuses `move` (and `zcam acquire`) with exit 1, naming `--home` and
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
import signal
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from zcam.config.errors import InputError
from zcam.rig.errors import ExitCode, PortBusy, StageError

if TYPE_CHECKING:
    from zcam.config.profile import Profile
    from zcam.rig.devices.factory import OpenedStage


def load_profile(name_or_path: str) -> Profile:
    """The validated profile (pydantic and the settings models are imported only when used)."""
    from zcam.config.profile import load_profile as load

    return load(name_or_path)


def open_stage(profile: Profile) -> OpenedStage:
    """The profile's stage driver, unconnected (the devices are imported only when used)."""
    from zcam.rig.devices.factory import open_stage as open_profile_stage

    return open_profile_stage(profile)


def check_move(profile: Profile, position_mm: float) -> None:
    """Refuse a target outside the stage's soft limits (InputError, nothing sent)."""
    low, high = profile.stage.soft_limits_mm
    if not low <= position_mm <= high:
        raise InputError(
            f"move: target {position_mm:.4f} mm: expected inside the stage soft limits "
            f"[{low}, {high}] mm"
        )


def _driver(stage: Any) -> Any:
    """The protocol driver behind an emulated stage (or the stage itself)."""
    return getattr(stage, "driver", stage)


def _report(
    profile: Profile, stage: Any, position_mm: float | None, **extra: Any
) -> dict[str, Any]:
    from zcam.rig.devices.stage import describe_reference

    driver = _driver(stage)
    report: dict[str, Any] = {"stage": stage.name, "firmware": stage.firmware}
    if state := getattr(driver, "found_state", ""):
        report["state"] = state
    if note := getattr(driver, "state_note", ""):
        report["note"] = note
    if position_mm is not None:
        report["position_mm"] = position_mm
        report["gap_mm"] = profile.geometry.gap_mm(position_mm)
    if reference := getattr(driver, "reference", ""):
        report["reference"] = describe_reference(reference)
    report["soft_limits_mm"] = list(profile.stage.soft_limits_mm)
    return report | extra


def _print(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, indent=2))
        return
    for key, value in report.items():
        shown = f"{value:.4f}" if isinstance(value, float) else value
        print(f"{key}: {shown}")


def _position(stage: Any) -> float | None:
    """The reading, or None while the controller cannot say (it is moving or held)."""
    from zcam.rig.errors import StageRejected

    try:
        return float(stage.position())
    except StageRejected:
        if getattr(_driver(stage), "identified", True):
            raise
        return None


def _status(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    with open_stage(profile) as stage:
        needs_homing = bool(getattr(stage, "needs_homing", False))
        _print(_report(profile, stage, _position(stage), needs_homing=needs_homing), args.json)
    return 0


def _home(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    with open_stage(profile) as stage:
        stage.home()
        _print(_report(profile, stage, stage.position()), args.json)
    return 0


def _stopping_on_interrupt(stage: Any, action: Callable[[], float]) -> float:
    """Run `action`; on Ctrl-C hold and stop the stage (a second Ctrl-C cannot cut the stop
    short, which is bounded by the deceleration time), then let the interrupt through."""
    try:
        return action()
    except KeyboardInterrupt:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            stage.stop()
        finally:
            signal.signal(signal.SIGINT, previous)
        raise


def _move(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    position_mm = profile.geometry.stage_mm(args.mm) if args.gap else args.mm
    check_move(profile, position_mm)
    with open_stage(profile) as stage:
        from zcam.rig.devices.stage import not_homed, reset_on_open

        if args.home:
            stage.home()
        elif getattr(stage, "needs_homing", False):
            raise not_homed(stage, profile.stage)
        elif getattr(_driver(stage), "reset_on_connect", False) and not profile.stage.homes:
            raise reset_on_open(stage, profile.stage)
        readback_mm = _stopping_on_interrupt(
            stage, lambda: stage.move_to(position_mm, profile.plan.settle_s)
        )
        _print(_report(profile, stage, readback_mm, commanded_mm=position_mm), args.json)
    return 0


def _stop(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    from zcam.rig.devices.ownership import holder, is_owned_port

    port = profile.stage.port
    owner = holder(port) if is_owned_port(port) else None
    if owner is None:
        with open_stage(profile) as stage:
            stage.stop()
            _print(_report(profile, stage, _position(stage)), args.json)
        return 0
    from zcam.rig.devices.service import request_stop

    reply = request_stop(port, owner)
    state = reply.get("state", {})
    report: dict[str, Any] = {"stage": port, "stopped_through": owner.describe()}
    if found := state.get("found_state"):
        report["state"] = found
    if reference := state.get("reference"):
        from zcam.rig.devices.stage import describe_reference

        report["reference"] = describe_reference(reference)
    position_mm = reply.get("result", {}).get("position_mm")
    if position_mm is not None:
        report["position_mm"] = float(position_mm)
        report["gap_mm"] = profile.geometry.gap_mm(float(position_mm))
    _print(report, args.json)
    return 0


def _serve(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    settings = profile.stage
    from zcam.rig.devices.ownership import is_owned_port

    if not is_owned_port(settings.port):
        raise InputError(
            f"stage.port: serve owns a serial device (/dev/ttyUSB0, a pty of zcam sim serve), "
            f"got {settings.port!r}"
        )
    from zcam.rig.devices.factory import stage_driver
    from zcam.rig.devices.service import OwnedStage

    def say(line: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {line}", flush=True)

    stage = OwnedStage(stage_driver(settings), service=True, on_request=say)
    previous = signal.signal(signal.SIGTERM, lambda *_: stage.released.set())
    code = ExitCode.OK
    try:
        stage.connect()
        homing = "; not homed" if stage.needs_homing else ""
        say(
            f"serving {settings.port} ({stage.firmware or settings.kind}; "
            f"{stage.found_state or 'state unknown'}{homing}) on {stage.lock.socket}; Ctrl-C or "
            f"zcam stage {args.profile} release to stop"
        )
        _watch(stage, say)
    except KeyboardInterrupt:
        code = ExitCode.INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
        stage.close()
    say(f"released {settings.port}")
    return code


def _watch(stage: Any, say: Callable[[str], None]) -> None:
    """Serve until released, reading between requests what the controller sends unasked: a
    reset (a brown-out, a DTR toggle, another program's ctrl-x) is said at once, and the stage
    is then unhomed until homed again."""
    trouble = ""
    while not stage.released.wait(0.2):
        try:
            lost = stage.watch()
        except StageError as exc:
            if str(exc) != trouble:
                trouble = str(exc)
                say(trouble)
            continue
        trouble = ""
        if lost:
            say(
                f"controller reset by itself: position lost, the stage is unhomed "
                f"({stage.found_state or 'state unknown'}); home it again before moving"
            )


def _release(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    from zcam.rig.devices.ownership import holder
    from zcam.rig.devices.service import request_release

    port = profile.stage.port
    owner = holder(port) if port != "sim" else None
    if owner is None:
        print(f"{port}: not held")
        return 0
    if not owner.service:
        raise PortBusy(port, owner.describe())
    request_release(port, owner)
    deadline = time.monotonic() + RELEASE_WAIT_S
    while holder(port) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    print(f"{port}: released by {owner.describe()}")
    return 0


RELEASE_WAIT_S = 30.0
"""How long `release` waits for the service to give the port back."""


def _grbl_only(profile: Profile, stage: Any, command: str) -> Any:
    driver = _driver(stage)
    if not hasattr(driver, command):
        raise InputError(
            f"stage.kind: {profile.stage.kind!r} has no {command}; it is a GRBL command"
        )
    return driver


def _unlock(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    with open_stage(profile) as stage:
        _grbl_only(profile, stage, "unlock").unlock()
        warning = "unlocked without homing: the position is not verified"
        if not getattr(stage, "served", False):
            warning += (
                f"; it holds for this command only (the next one's connection trusts no "
                f"position it has not seen homed): unlock through zcam stage {args.profile} "
                "serve to move"
            )
        _print(_report(profile, stage, _position(stage), warning=warning), args.json)
    return 0


def _resume(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    with open_stage(profile) as stage:
        _grbl_only(profile, stage, "resume").resume()
        _print(_report(profile, stage, _position(stage)), args.json)
    return 0


COMMANDS = (
    ("status", _status, "print firmware, state, position and gap"),
    ("home", _home, "run the homing cycle"),
    ("move", _move, "move to a stage reading (mm) inside the soft limits"),
    ("stop", _stop, "stop motion with deceleration, keeping the position (from any state)"),
    ("unlock", _unlock, "clear a GRBL alarm lock without homing ($X; position unverified)"),
    ("resume", _resume, "end a GRBL feed hold (~), resuming any interrupted move"),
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
