"""X-ray Projector: x-ray transmission images of animated spline surfaces and meshes.

This folder is both the Blender extension (``register``/``unregister`` below)
and the plain-Python package ``xray_projector``: ``import xray_projector.compute``
works without Blender, because nothing here imports ``bpy`` until Blender
calls ``register``.
"""

__version__ = "0.1.0"


def register():
    from . import addon

    addon.register()


def unregister():
    from . import addon

    addon.unregister()
