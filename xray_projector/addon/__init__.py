"""The Blender layer: properties, panels, operators, scene extraction, Blender CLI.

Imported by the extension's ``register`` only, so ``import xray_projector``
never needs ``bpy``. Submodules import ``bpy`` themselves; ``addon.api`` is
the scripting entry point (``render_scene``, ``export_scene``).
"""

from __future__ import annotations

import logging

_MODULES = ("preferences", "properties", "versioning", "images", "timeline", "operators", "panels", "presets", "menus", "engine", "overlay", "cli")


def _modules():
    import importlib

    return [importlib.import_module(f"{__name__}.{name}") for name in _MODULES]


def _readable_record(record: logging.LogRecord) -> bool:
    """The engine's log lines as the add-on's reports read (``errors.readable``)."""
    from .errors import readable

    record.msg, record.args = readable(record.getMessage()), ()
    return True


def _setup_logging():
    root = logging.getLogger(__name__.rpartition(".")[0])
    if not any(getattr(h, "_xray_projector", False) for h in root.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("X-ray Projector: %(levelname)s: %(message)s"))
        handler.addFilter(_readable_record)
        handler._xray_projector = True
        root.addHandler(handler)
        root.setLevel(logging.WARNING)
        root.propagate = False


def register():
    _setup_logging()
    for module in _modules():
        module.register()


def unregister():
    for module in reversed(_modules()):
        module.unregister()


def __getattr__(name):
    if name == "api":
        import importlib

        return importlib.import_module(f"{__name__}.api")
    raise AttributeError(name)
