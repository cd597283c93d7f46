"""How the benchmarks time a step: the best of a few repeats after one untimed warm-up call.
Imported by the scripts beside it (`python benchmarks/NAME.py` puts this folder first on the
path)."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_time_s(action: Callable[[], object], repeats: int) -> float:
    """The shortest wall time of `repeats` calls of `action`, after one call not timed."""
    action()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        action()
        times.append(time.perf_counter() - start)
    return min(times)
