"""`zcam cache info|clear`: the on-disk cache of 3D kernels and of FISTA's eigenpairs.

The folder is $ZCAM_CACHE_DIR/kernels (default ~/.cache/zcam/kernels) and holds at most
$ZCAM_CACHE_MAX_MB megabytes (default 2048); the least recently used entries go first. Kernels
and eigenpairs are rebuilt when missing, so clearing loses nothing but the time to rebuild them.
"""

from __future__ import annotations

import argparse
import json


def _info(args: argparse.Namespace) -> int:
    from zcam.recon.kernel_cache import cache_info

    info = cache_info()
    figures = {
        "folder": str(info.folder),
        "kernels": info.kernels,
        "eigenpair_sets": info.eigenpair_sets,
        "size_mb": round(info.total_bytes / 1e6, 3),
        "max_mb": round(info.max_bytes / 1e6, 3),
    }
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            print(f"{key}: {value}")
    return 0


def _clear(args: argparse.Namespace) -> int:
    from zcam.recon.kernel_cache import cache_info, clear_cache

    info = cache_info()
    clear_cache(info.folder)
    print(f"{info.folder}: removed {info.kernels} kernels and {info.eigenpair_sets} eigenpair sets")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `zcam cache`."""
    parser = subparsers.add_parser(
        "cache",
        help="show or empty the kernel cache",
        description=__doc__.split("\n\n", 1)[1],
    )
    commands = parser.add_subparsers(dest="cache_command", required=True, metavar="{info,clear}")
    info = commands.add_parser("info", help="where the cache is, how many kernels, how big")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=_info)
    clear = commands.add_parser("clear", help="remove every cached kernel")
    clear.set_defaults(func=_clear)
