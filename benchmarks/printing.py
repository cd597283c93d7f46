"""How the benchmarks print their figures: one JSON object (`--json`), or one aligned line per
figure, floats to four significant digits. Imported by the scripts beside it
(`python benchmarks/NAME.py` puts this folder first on the path)."""

from __future__ import annotations

import json


def print_figures(figures: dict[str, object], as_json: bool, width: int = 28) -> None:
    """Print `figures` as JSON or as `name value` lines."""
    if as_json:
        print(json.dumps(figures, indent=2))
        return
    for name, value in figures.items():
        shown = f"{value:.4g}" if isinstance(value, float) else value
        print(f"{name:{width}s} {shown}")
