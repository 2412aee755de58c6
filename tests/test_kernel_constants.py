"""The host's copies of the kernels' layout constants (compute/opencl/projector.py) against
the ``#define``s in the kernel sources they describe: a counter or parameter moved on one side
only would make the host read another counter, or the kernels another view's parameters."""

import re

from xray_projector.compute.opencl import projector
from xray_projector.compute.opencl.device import kernel_source

DEFINE = re.compile(r"^#define\s+(\w+)\s+(0x[0-9a-fA-F]+u?|\d+)\b", re.M)


def kernel_defines(*files: str) -> dict[str, int]:
    return {name: int(value.rstrip("u"), 0) for name, value in DEFINE.findall(kernel_source(*files))}


def test_counter_and_parameter_layout_match_the_kernels():
    defines = kernel_defines("fragments.h", "project.cl", "rasterize.cl")
    for name in ("COUNTERS_PER_VIEW", "COUNTER_TAIL", "COUNTER_SCRATCH", "COUNTER_LARGE", "COUNTER_UNPAIRED",
                 "COUNTER_STRADDLING", "NULL_NODE", "VIEW_PARAMS", "COLUMN_LINE"):
        assert getattr(projector, name) == defines[name], name
    # the counters a tiled view resets per tile are the first ones, tail, scratch and large
    assert {defines["COUNTER_TAIL"], defines["COUNTER_SCRATCH"], defines["COUNTER_LARGE"]} == set(
        range(projector.TILE_COUNTERS))
