"""`zcam config show|check|copy`: print a validated profile, check one, or copy a bundled one.

`check` runs everything that `zcam plan` and `zcam acquire` check before a device is opened
(the profile's validation, then `rig.plan.checked_plan`: limits, backlash, tolerance, duration,
devices) and also that every file the profile names exists; each problem is one line naming
the file and the key, and the exit code is 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _show_template(name: str, as_json: bool) -> bool:
    """Print a bench template (a profile with `FILL IN` values) as it is; False if not one."""
    import tomllib

    from zcam.config.profile import resolve_profile_path
    from zcam.config.stage import PLACEHOLDER

    path = resolve_profile_path(name)
    text = path.read_text(encoding="utf-8") if path.is_file() else ""
    if PLACEHOLDER not in text:
        return False
    print(
        json.dumps(tomllib.loads(text), indent=2) if as_json else text, end="\n" if as_json else ""
    )
    print(
        f"zcam: {path.name}: a template; copy it (zcam config copy {name} rig.toml), replace "
        f"every {PLACEHOLDER} value, then zcam config check rig.toml",
        file=sys.stderr,
    )
    return True


def _show(args: argparse.Namespace) -> int:
    from zcam.config import toml_text
    from zcam.config.errors import InputError
    from zcam.config.profile import load_profile

    try:
        profile = load_profile(args.profile)
    except InputError:
        if _show_template(args.profile, args.json):
            return 0
        raise
    data = profile.model_dump(mode="json")
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(toml_text.dumps(data), end="")
    return 0


def _check(args: argparse.Namespace) -> int:
    from zcam.config.errors import InputError
    from zcam.config.profile import (
        ProfileError,
        load_profile,
        missing_files,
        problems_of,
        profile_source,
    )
    from zcam.rig.plan import checked_plan, profile_duration_s

    profile = load_profile(args.file)
    source = profile_source(args.file)
    lines = [f"{source}: {line}" for line in missing_files(profile)]
    try:
        with problems_of(source):
            plan = checked_plan(profile)
    except ProfileError as exc:
        lines.extend(exc.lines)
    if not lines and profile.mask.kind == "file":
        from zcam.recon.masks import mask_from_settings

        try:
            mask_from_settings(profile.mask)  # read and sized as acquire and reconstruct will
        except InputError as exc:
            lines.append(f"{source}: mask.path: {exc}")
    if lines:
        raise ProfileError(lines)
    low, high = plan.soft_limits_mm
    duration_s = profile_duration_s(profile, plan.events)
    if args.json:
        checked = {"profile": str(args.file), "ok": True}
        checked |= {"events": len(plan.events), "soft_limits_mm": [low, high]}
        print(json.dumps(checked | {"duration_s": duration_s}, indent=2))
        return 0
    print(
        f"{args.file}: ok; {len(plan.events)} events inside the soft limits [{low}, {high}] mm, "
        f"about {duration_s:.1f} s",
        file=sys.stderr,
    )
    return 0


def _copy(args: argparse.Namespace) -> int:
    import shutil

    from zcam.config.errors import InputError
    from zcam.config.profile import PROFILE_DIR, bundled_profiles

    source = PROFILE_DIR / f"{args.name}.toml"
    if not source.is_file():
        raise InputError(
            f"{args.name}: no bundled profile of that name (bundled: {', '.join(bundled_profiles())})"
        )
    if args.file.exists():
        raise InputError(f"{args.file}: already exists; choose another file name")
    if not args.file.parent.is_dir():
        raise InputError(f"{args.file}: folder {args.file.parent} does not exist")
    shutil.copyfile(source, args.file)
    print(
        f"{args.file}: copied from the bundled {args.name!r}; fill in and check with zcam config check {args.file}",
        file=sys.stderr,
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam config`."""
    parser = subparsers.add_parser(
        "config",
        help="show or check a profile",
        description="Show a validated profile with its defaults, or check a file.",
    )
    commands = parser.add_subparsers(
        dest="config_command", required=True, metavar="{show,check,copy}"
    )
    show = commands.add_parser("show", help="print a profile with every default filled in (TOML)")
    show.add_argument(
        "profile",
        nargs="?",
        default="sim",
        help="bundled profile name or path to a .toml file (default: sim)",
    )
    show.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    show.set_defaults(func=_show)
    check = commands.add_parser(
        "check",
        help="validate a profile and its plan (as zcam plan does); exit 0 if valid, 2 with one "
        "line per problem",
    )
    check.add_argument("file", help="profile name or path to a .toml file")
    check.add_argument(
        "--json", action="store_true", help="print the check's result as JSON (problems: stderr)"
    )
    check.set_defaults(func=_check)
    copy = commands.add_parser(
        "copy", help="copy a bundled profile (comments included) to a file to edit"
    )
    copy.add_argument("name", help="bundled profile name, e.g. bench-grbl")
    copy.add_argument("file", type=Path, help="where to write it (must not exist)")
    copy.set_defaults(func=_copy)
