"""X-ray Projector: x-ray transmission images of animated spline surfaces and meshes.

This folder is both the Blender extension (``register``/``unregister`` below,
``blender_manifest.toml`` beside it) and the plain-Python package ``xray_projector``
(``pip install -e .`` at the repository root): ``import xray_projector.compute``
works without Blender, because nothing here imports ``bpy`` until Blender
calls ``register``.
"""

from ._version import __version__  # noqa: F401


def register():
    from . import addon

    addon.register()


def unregister():
    from . import addon

    addon.unregister()
