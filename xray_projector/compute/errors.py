"""Exceptions raised by the compute engine.

Every error a user can cause by bad input is a ``XrayError`` subclass whose
message names the file, object or field at fault, so the CLI and the Blender
layer can report it without a traceback.
"""


class XrayError(Exception):
    """Base class of every error the engine reports to a user."""


class SceneError(XrayError):
    """The scene description is malformed or inconsistent."""


class DeviceError(XrayError):
    """No usable OpenCL platform or device."""


class OutputError(XrayError):
    """Results could not be written."""
