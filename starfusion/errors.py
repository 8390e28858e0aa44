"""Exception and warning tree: everything starfusion raises derives from one base.

Input problems are ``InputError`` (also a ``ValueError``) with a message that names
the bad value and says what to pass instead.
"""

from __future__ import annotations


class StarfusionError(Exception):
    """Base class of every error starfusion raises on purpose."""


class InputError(StarfusionError, ValueError):
    """An argument, file or message that cannot be used as given."""


class TimeInputError(InputError):
    """A time that is naive, malformed or outside what can be represented."""


class DependencyMissingError(StarfusionError, RuntimeError):
    """An optional component (system package, solver, index file) is not installed."""


class StarfusionWarning(UserWarning):
    """Base class of warnings that change the meaning or accuracy of a result."""


class EarthOrientationWarning(StarfusionWarning):
    """UT1-UTC or polar motion is not known for a time; a bound was used instead."""
