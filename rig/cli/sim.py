"""`zcam sim serve KIND`: serve a controller emulator on a pty until interrupted.

Prints the device path on stdout (one line, flushed) and serves until SIGINT or SIGTERM, then
closes the pty and exits 130 (interrupted, DESIGN.md §7). `--faults KEY=VALUE,...` injects
faults into the emulator, with the keys of a profile's `[sim.stage_faults]` block (checked
the same way: a bad key or value exits 2 naming it, before anything is served). KIND is a
registered stage backend with an emulator (`grbl`, `zaber`; config.stage.STAGE_BACKENDS); another
exits 2 listing them.

The emulated controller is a stock one (GRBL 1.1h defaults: `$22=0`, 250 steps/mm, …; a Zaber
as shipped) unless `--profile P` gives it the controller P's `[stage]` block describes, as
`port = "sim"` would start it (GRBL: homing, soft and hard limits on, the block's steps, rates,
homing direction and pull-off, then its `[stage.controller_settings]`), so that P's bench
sequence runs against it as written; P's `stage.port` is not read (it is to be the printed pty),
and only its `[stage]`, `[geometry]` and `[plan]` blocks must be valid. A GRBL emulator resets
whenever its port opens, as an Arduino does; `--no-auto-reset` makes it a board on a USB-serial
adapter that does not (a CNC shield), which keeps its state between connections. SIGUSR1 browns
the board out (`power_cycle`): it resets at once, losing its position, as a power dip or a DTR
toggle would.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import TYPE_CHECKING, Any

from zcam.config.errors import InputError
from zcam.rig.errors import ExitCode

if TYPE_CHECKING:
    from zcam.config.stage import StageBlock
    from zcam.rig.devices.stage import EmulatedController
    from zcam.sim.faults import Faults


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def profile_stage(name_or_path: str) -> StageBlock:
    """The `[stage]` block of a profile as the controller to emulate: validated with the
    profile's geometry and plan (the homing checks need them), its port taken as the
    emulator's own."""
    import tomllib

    from zcam.config.profile import read_profile_text, resolve_profile_path, validate_profile

    path = resolve_profile_path(name_or_path)
    try:
        data = tomllib.loads(read_profile_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--profile: {path.name}: not valid TOML: {exc}") from None
    stage = data.get("stage", {})
    if not isinstance(stage, dict):
        raise InputError(f"--profile: {path.name}: stage: expected a [stage] table")
    subset: dict[str, Any] = {key: data[key] for key in ("geometry", "plan") if key in data}
    subset["stage"] = stage | {"port": "sim"}
    return validate_profile(subset, source=path.name, base_dir=path.parent).stage


def _emulator(args: argparse.Namespace, faults: Faults) -> EmulatedController:
    from zcam.config.stage import stage_backend
    from zcam.sim.emulators import emulator_function

    emulate = emulator_function(args.controller)
    if args.no_auto_reset and not stage_backend(args.controller).resets_on_open:
        raise InputError(
            f"--no-auto-reset: a {args.controller} controller does not reset when its port opens"
        )
    reset = {"auto_reset": False} if args.no_auto_reset else {}
    if args.profile is None:
        stock: EmulatedController = emulate(None, faults, time_scale=args.time_scale, **reset)
        return stock
    settings = profile_stage(args.profile)
    if settings.kind != args.controller:
        raise InputError(
            f"--profile: {args.profile} describes a {settings.kind} stage, not {args.controller}"
        )
    from zcam.rig.devices.factory import stage_emulator

    return stage_emulator(settings, faults, time_scale=args.time_scale, **reset)


def _serve(args: argparse.Namespace) -> int:
    from zcam.config.sim import StageFaults
    from zcam.sim.faults import faults_from_settings

    faults = faults_from_settings(StageFaults.from_spec(args.faults))
    emulator = _emulator(args, faults)
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    power_cycle = getattr(emulator, "power_cycle", None)
    previous_usr1 = signal.signal(signal.SIGUSR1, lambda *_: power_cycle() if power_cycle else None)
    emulator.start()
    try:
        print(emulator.port, flush=True)
        print(f"serving {args.controller} on {emulator.port}; Ctrl-C to stop", file=sys.stderr)
        while not interrupted.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        emulator.stop()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGUSR1, previous_usr1)
    return ExitCode.INTERRUPTED


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam sim serve`."""
    parser = subparsers.add_parser(
        "sim", help="simulated devices", description="Run simulated rig devices."
    )
    commands = parser.add_subparsers(dest="sim_command", required=True, metavar="{serve}")
    serve = commands.add_parser(
        "serve",
        help="serve a controller emulator on a pseudo-terminal until Ctrl-C",
        description="Print the emulator's device path, then serve it until Ctrl-C (exit 130).",
    )
    serve.add_argument(
        "controller",
        metavar="KIND",
        help="which stage backend's controller to emulate (grbl, zaber)",
    )
    serve.add_argument(
        "--time-scale",
        type=_positive_float,
        default=1.0,
        help="wall-clock seconds per physical second of motion (default 1)",
    )
    serve.add_argument(
        "--faults",
        default="",
        metavar="KEY=VALUE,...",
        help="faults to inject, with the keys of a profile's [sim.stage_faults] block, e.g. "
        "drop_reply_to=3,reply_delay_s=0.05 (default: none)",
    )
    serve.add_argument(
        "--profile",
        metavar="PROFILE",
        help="emulate the controller PROFILE's [stage] block describes, as port = 'sim' would "
        "(its port is not read); default: a stock controller",
    )
    serve.add_argument(
        "--no-auto-reset",
        action="store_true",
        help="GRBL only: a board that does not reset when its port opens (keeps its state "
        "between connections); default: it resets, as an Arduino does",
    )
    serve.set_defaults(func=_serve)
