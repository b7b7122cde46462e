"""The one base class of user errors: bad config, bad data, bad checkpoint, missing device.

Every command (train, eval, bench, data, report, sweep, predict, export) prints a :class:`UserError` once, as
``error: <message>`` on stderr, and exits with status 2, no traceback: the message names the file or key and
the fix. Anything else is an internal fault and keeps its traceback.

Error classes keep their older bases as well (``ValueError``, ``FileNotFoundError``, ...) so code that catches
those still does.
"""

from __future__ import annotations

#: The exit status of a command refused for bad input.
USER_ERROR_EXIT = 2


class UserError(Exception):
    """Bad input from the user (a config key, a file, a checkpoint, a device); the message says how to fix it."""


class ConfigKeyError(UserError, KeyError):
    """A config key the schema does not know (an override or a file), or a required key left unset."""

    def __str__(self) -> str:  # KeyError quotes its argument; a user reads the message as it is
        return str(self.args[0]) if self.args else ""


class DeviceError(UserError, RuntimeError):
    """The requested accelerator is not there (e.g. ``trainer=gpu`` without CUDA)."""
