"""The compute engine: plain Python, numpy and pyopencl, no ``bpy``.

Data flows one way: scene file or dict -> ``Scene`` -> device buffers ->
kernels -> numpy arrays -> EXR files. ``render`` imports pyopencl only
when called, so the scene model can be used where OpenCL is missing.
"""

from .errors import DeviceError, OutputError, SceneError, XrayError
from .loading import load_scene
from .scene.model import Material, MeshObject, Scene


def render(scene, device=None, outputs=("line_integral",), **options):
    """Project every view of ``scene``; see ``compute.rendering.render``."""
    from .rendering import render as _render

    return _render(scene, device=device, outputs=outputs, **options)


__all__ = [
    "DeviceError",
    "Material",
    "MeshObject",
    "OutputError",
    "Scene",
    "SceneError",
    "XrayError",
    "load_scene",
    "render",
]
