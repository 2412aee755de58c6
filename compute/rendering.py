"""``render``: the one-call entry point of the compute engine.

Projectors (an OpenCL context with compiled programs and device buffers)
are kept per device and strategy, so a sweep of many calls compiles once.
"""

from __future__ import annotations

from .projector import Projector

_projectors: dict[tuple, Projector] = {}


def get_projector(device=None, strategy: str = "local", **options) -> Projector:
    key = (str(device) if device is not None else None, strategy, tuple(sorted(options.items())))
    if key not in _projectors:
        _projectors[key] = Projector(device=device, strategy=strategy, **options)
    return _projectors[key]


def render(scene, device=None, outputs=("line_integral",), views=None, strategy="local", progress=None, **options):
    """Project ``scene``; returns float32 arrays of shape (views, H, W).

    ``outputs`` may name ``line_integral`` (sum of mu*L, always returned),
    ``intensity`` (i0 * exp(-line_integral)) and ``path_length`` (one array
    ``path_length.<material>`` in mm per material). ``device`` is a spec for
    ``compute.device.choose_device`` or a pyopencl device.
    """
    projector = get_projector(device, strategy, **options)
    return projector.render(scene, views=views, outputs=outputs, progress=progress)
