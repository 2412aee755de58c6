"""The add-on's errors, below every other add-on module so that any of them may raise them.

``SettingsError`` is also importable from ``addon.settings``, where it always was.
"""

from __future__ import annotations

from ..compute.errors import XrayError


class SettingsError(XrayError, ValueError):
    """A setting out of range; the message names it."""
