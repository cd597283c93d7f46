"""A calibration that fails on valid input: `CalibrationError`, exit 1 (zcam.config.errors).

The user's input (a run, a depth, an option) may be perfectly valid and the fit still impossible
physically: a two-depth fit that puts the source at or behind the mask, a registration whose
scale implies a gap at or behind the mask. That is the rig's or the data's failure, not the user's mistake, so it is not an
`InputError` (exit 2) but a `CalibrationError` (exit 1), whose message says what to check.
"""

from zcam.config.errors import ZcamError


class CalibrationError(ZcamError, RuntimeError):
    """The calibration's data admit no physical fit."""
