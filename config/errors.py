"""The root of zcam's errors, the one exception type for invalid input (profiles, arguments,
files), on which the CLI exits 2, and `printable`, which escapes the control characters of a name
before it is shown.

    ZcamError: every error zcam raises on purpose; its message is one line per problem
    ├── InputError (a ValueError): the user's input is invalid (exit 2)
    ├── RigError (a RuntimeError, zcam.rig.errors): a device or a run failed (exit 1)
    └── CalibrationError (a RuntimeError, zcam.calib.errors): the data admit no physical fit (exit 1)

The root lives here, at the bottom of the layers (config ← recon ← calib ← rig), so that every
layer's errors can derive from it; `except zcam.ZcamError` catches all of them and nothing else.
"""


class ZcamError(Exception):
    """An error zcam raised on purpose (not a bug); the message is one line per problem."""


class InputError(ZcamError, ValueError):
    """Invalid input; the message is one line per problem, each naming the field or file."""


def printable(text: str) -> str:
    """`text` with its control characters (a newline, an escape sequence, a carriage return)
    written as escapes (`\\n`, `\\x1b`), so that a name cannot forge or hide output."""
    return "".join(
        ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in text
    )
