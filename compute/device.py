"""Choosing an OpenCL device and building the projector's programs.

A device is picked by ``--device`` / the ``device`` argument, else by the
environment variable ``XRAY_PROJECTOR_DEVICE``, else the first GPU with
double precision, else the first device with double precision. A spec is
``"P:D"`` (platform and device index, as ``python -m xray_projector devices``
lists them) or a case-insensitive part of the device or platform name.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import DeviceError

ENV_VAR = "XRAY_PROJECTOR_DEVICE"
KERNEL_DIR = Path(__file__).resolve().parent.parent / "kernels"

INSTALL_HINT = (
    "no OpenCL platform found. Install a GPU driver that provides OpenCL "
    "(NVIDIA, AMD or Intel), or the CPU runtime: pip install pocl-binary-distribution"
)


@dataclass(frozen=True)
class DeviceInfo:
    spec: str  # "P:D"
    platform: str
    name: str
    kind: str  # GPU, CPU, ...
    fp64: bool
    memory_mb: int


def _platforms():
    try:
        import pyopencl as cl
    except ImportError as exc:
        raise DeviceError(f"pyopencl is not installed ({exc}); pip install pyopencl") from None
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        raise DeviceError(INSTALL_HINT) from None
    if not platforms:
        raise DeviceError(INSTALL_HINT)
    return platforms


def _devices() -> list[tuple]:
    """(spec "P:D", platform, device) of every device; a platform that cannot list its devices is skipped."""
    import pyopencl as cl

    found = []
    for p, platform in enumerate(_platforms()):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        found += [(f"{p}:{d}", platform, device) for d, device in enumerate(devices)]
    return found


def _has_fp64(device) -> bool:
    return "cl_khr_fp64" in device.extensions


def list_devices() -> list[DeviceInfo]:
    import pyopencl as cl

    infos = [
        DeviceInfo(
            spec=spec,
            platform=platform.name.strip(),
            name=device.name.strip(),
            kind=cl.device_type.to_string(device.type),
            fp64=_has_fp64(device),
            memory_mb=device.global_mem_size // 2**20,
        )
        for spec, platform, device in _devices()
    ]
    if not infos:
        raise DeviceError(INSTALL_HINT)
    return infos


def choose_device(spec: str | None = None):
    """The pyopencl device named by ``spec``, the environment, or the default rule."""
    import pyopencl as cl

    spec = spec if spec is not None else os.environ.get(ENV_VAR) or None
    candidates = _devices()
    if not candidates:
        raise DeviceError(INSTALL_HINT)
    if spec:
        if re.fullmatch(r"\d+:\d+", spec.strip()):
            chosen = [c for c in candidates if c[0] == spec.strip()]
        else:
            needle = spec.lower()
            chosen = [c for c in candidates if needle in c[2].name.lower() or needle in c[1].name.lower()]
        if not chosen:
            listing = "; ".join(f"{s} {dev.name.strip()}" for s, _, dev in candidates)
            raise DeviceError(f"no OpenCL device matches {spec!r} (available: {listing})")
        device = chosen[0][2]
    else:
        usable = [c for c in candidates if _has_fp64(c[2])]
        gpus = [c for c in usable if c[2].type & cl.device_type.GPU]
        if not (gpus or usable):
            raise DeviceError("no OpenCL device supports double precision (cl_khr_fp64), which the projector needs")
        device = (gpus or usable)[0][2]
    if not _has_fp64(device):
        raise DeviceError(f"device {device.name.strip()!r} lacks double precision (cl_khr_fp64), which the projector needs")
    return device


def kernel_source(*names: str) -> str:
    """Concatenate kernel files, expanding ``#include "x.h"`` from kernels/.

    Expanding here (not with -I) keeps the compiled-program cache honest: its
    key is the full source text, headers included.
    """
    out = []
    for name in names:
        for line in (KERNEL_DIR / name).read_text().splitlines():
            match = re.match(r'\s*#include\s+"([^"]+)"', line)
            out.append(kernel_source(match.group(1)) if match else line)
    return "\n".join(out)


def build_program(context, names: tuple[str, ...], options: tuple[str, ...] = ()):
    """The program of kernel files ``names`` (compute/program_cache.py keeps it on disk)."""
    return build_source(context, kernel_source(*names), options, ", ".join(names))


def build_source(context, source: str, options: tuple[str, ...] = (), label: str = "kernels"):
    import pyopencl as cl

    from .program_cache import build

    try:
        return build(context, source, tuple(options))
    except cl.Error as exc:
        raise DeviceError(f"OpenCL build of {label} failed:\n{exc}") from None
