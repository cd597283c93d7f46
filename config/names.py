"""How a message names an argument: as its reader knows it, by the parameter (`out`,
`allow_damaged=True`) to a Python caller, by the command-line flag (`--out`, `--allow-damaged`)
to a command's user.

Code below the command line writes `option("out")` and
`setting("allow_damaged")`; the command line runs each command inside `command_line_names`,
which spells them as flags: `--` and the name with dashes, or the command line's own spelling
where it differs (`binning` is `--bin`).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator, Mapping
from typing import Any

_FLAGS: contextvars.ContextVar[Mapping[str, str] | None] = contextvars.ContextVar(
    "zcam_command_line_flags", default=None
)


@contextlib.contextmanager
def command_line_names(flags: Mapping[str, str]) -> Iterator[None]:
    """Inside, `option` and `setting` name arguments by their command-line flags; `flags` maps
    the parameters whose flag is not `--` and the name with dashes."""
    token = _FLAGS.set(flags)
    try:
        yield
    finally:
        _FLAGS.reset(token)


def option(name: str) -> str:
    """How a message names the argument `name`: the parameter, or its command-line flag."""
    flags = _FLAGS.get()
    if flags is None:
        return name
    return flags.get(name, "--" + name.replace("_", "-"))


def setting(name: str, value: Any = True) -> str:
    """How a message tells its reader to give the argument `name` a value (or a placeholder
    such as "P"): `binning=2` or `--bin 2`; for True (a switch) `allow_damaged=True` or
    `--allow-damaged`."""
    if _FLAGS.get() is None:
        return f"{name}={value}"
    return option(name) if value is True else f"{option(name)} {value}"
