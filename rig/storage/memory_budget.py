"""How much memory a reader may allocate for what a file says it holds.

Every reader of a foreign or stored file (TIFF, npz, PNG, a run's frames) checks the size its
header claims against one budget before it allocates anything, and refuses a larger claim with
one line naming the file: a header can claim terabytes in a few bytes, and a zip member can
inflate a thousandfold. The budget is `ZCAM_MEMORY_BUDGET` (bytes, or with a suffix K, M, G or
T, powers of 1024) when that is set, else half of the memory available now (Linux's
MemAvailable; the physical memory elsewhere).
"""

from __future__ import annotations

import os

from zcam.config.errors import InputError

BUDGET_VARIABLE = "ZCAM_MEMORY_BUDGET"
_SUFFIXES = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def memory_budget_bytes() -> int:
    """The most bytes a reader may allocate for one file's contents (see the module docstring)."""
    text = os.environ.get(BUDGET_VARIABLE, "").strip()
    if not text:
        return _available_bytes() // 2
    number, suffix = text.rstrip("KMGTkmgtBb"), text[len(text.rstrip("KMGTkmgtBb")) :]
    suffix = suffix.upper().rstrip("B")
    try:
        value = float(number) * _SUFFIXES[suffix]
    except (ValueError, KeyError):
        raise InputError(
            f"{BUDGET_VARIABLE}: expected a size in bytes (e.g. 4G, 512M), got {text!r}"
        ) from None
    if not value >= 1:
        raise InputError(f"{BUDGET_VARIABLE}: expected a size of at least 1 byte, got {text!r}")
    return int(value)


def check_claim(nbytes: int, where: str, what: str, budget: int | None = None) -> None:
    """Refuse a file whose header claims `nbytes` for `what` beyond the memory budget."""
    limit = memory_budget_bytes() if budget is None else budget
    if nbytes > limit:
        raise InputError(
            f"{where}: {what} would need {_size(nbytes)}, more than the memory budget of "
            f"{_size(limit)} (set {BUDGET_VARIABLE} to allow more)"
        )


def _size(nbytes: int) -> str:
    for unit, factor in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= factor:
            return f"{nbytes / factor:.1f} {unit}"
    return f"{nbytes} bytes"
