"""The add-on's errors, below every other add-on module so that any of them may raise them.

``SettingsError`` is also importable from ``addon.settings``, where it always was. ``readable``
is the one rule for how the add-on shows the engine's messages (reports, the log).
"""

from __future__ import annotations

import re

from ..compute.errors import XrayError


class SettingsError(XrayError, ValueError):
    """A setting out of range; the message names it."""


# The engine's messages locate a fault in the scene file ("(objects[2])", "<dict>: "), which a
# Blender user never sees; the object's name, the view and the field stay.
_FILE_LOCATIONS = re.compile(r"<dict>: | \(objects\[\d+\]\)")


def readable(message: str) -> str:
    """An engine message as the add-on shows it: without the scene file's internal locations."""
    return _FILE_LOCATIONS.sub("", message)


def scene_label(scene) -> str:
    """How messages name a Blender scene (the engine's ``where`` for a scene the add-on extracted)."""
    return f"scene {scene.name!r}"


# The engine's folder messages name its command-line flags; the panel has the "Overwrite" checkbox
# (Output) and no resume. The Blender command line keeps the flags, which it shares. Where the
# engine says what to change in the scene file, the panel's controls are named too.
_FLAGS_AS_CONTROLS = (
    (re.compile(r"use (?:overwrite / )?--overwrite"), 'tick "Overwrite" (Output panel)'),
    (re.compile(r", or --resume to complete it"), ""),
    (re.compile(r"or --overwrite"), 'or tick "Overwrite" (Output panel)'),
    # the engine's exact check after tessellation (a surface the add-on's checks could not decide)
    (re.compile(r"move it in front of the source$"),
     "move it in front of the source, increase SID or use Fit to Objects (Geometry panel)"),
)


def for_panel(message: str) -> str:
    """``readable(message)`` naming the panel's controls instead of command-line flags."""
    message = readable(message)
    for pattern, control in _FLAGS_AS_CONTROLS:
        message = pattern.sub(control, message)
    return message
