"""The one device rule (compute/opencl/device.py) when pyopencl itself is missing."""

import sys

import pytest

from xray_projector.compute.errors import DeviceError
from xray_projector.compute.opencl import device


@pytest.mark.parametrize("call", [device.choose_device, device.list_devices])
def test_a_missing_pyopencl_is_a_device_error_not_an_import_error(call, monkeypatch):
    """Without pyopencl the device rule says what to install (one line), whichever entry is used."""
    monkeypatch.setitem(sys.modules, "pyopencl", None)  # `import pyopencl` now raises ImportError
    with pytest.raises(DeviceError, match="pyopencl is not installed"):
        call()
