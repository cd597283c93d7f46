"""The root of zcam's errors, and the one exception type for invalid input (profiles,
arguments, files), on which the CLI exits 2.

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
