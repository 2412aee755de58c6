"""Fixtures shared by several test modules."""

import pytest


@pytest.fixture(scope="module")
def backend():
    """"opencl" when an OpenCL device is there for the FDK backprojection, else "numpy"."""
    from xray_projector.compute.errors import DeviceError
    from xray_projector.compute.fdk import default_queue

    try:
        default_queue()
    except DeviceError:
        return "numpy"
    return "opencl"


@pytest.fixture(scope="module")
def addon():
    """The extension enabled in the bpy module (tests/blender_env.py)."""
    import blender_env

    return blender_env.enable()


@pytest.fixture()
def scene(addon):
    """An empty Blender scene, emptied again afterwards; modules with scenes of their own
    (not Blender's) define their own ``scene`` fixture, which wins."""
    import blender_env

    sc = blender_env.reset()
    yield sc
    blender_env.reset()
