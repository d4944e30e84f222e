"""Errors a user can act on.

Every stage raises :class:`UserError` (or a subclass) for bad input. The CLI prints
``fourdmesh: <message>`` on one line and exits with status 2; anything else is an
internal failure (status 1, traceback only with ``--debug``).

A message says what is wrong, where, and what to do, e.g.::

    raise UserError("tests/leaf.stl: the surface forms an enclosure (it has no boundary); "
                    "fourdmesh needs an open surface that is one disk")
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: exit status 2 with a one-line message."""

    exit_code = 2

    def __init__(self, message: str):
        # Keep the message on one line, whatever the caller built.
        super().__init__(" ".join(str(message).split()))


class ProfileError(UserError):
    """A printer profile or calibration file that cannot be used."""


class SurfaceError(UserError):
    """A surface file the methods cannot work on."""


class GcodeError(UserError):
    """G-code that must not be sent (outside the build volume, too hot, unreadable)."""


class PrinterError(UserError):
    """The printer or port cannot be used (no such port, not a printer, halted)."""


class OutputError(UserError, OSError):
    """A file fourdmesh writes cannot be written there (a folder in the way, no permission, disk full).

    Also an OSError, so that a caller that carries on when a side file cannot be written (a running
    job's journal) still catches it as before.
    """
