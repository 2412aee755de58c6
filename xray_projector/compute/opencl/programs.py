"""An on-disk cache of compiled OpenCL programs.

Building the projector's kernels takes seconds on some drivers; a sweep run
from a script or the command line pays that at every start. The first build
of a (source, options, device, driver) combination stores the device binary;
later processes load it with ``clCreateProgramWithBinary`` instead of
compiling. pyopencl's own binary cache is skipped for PoCL and NVIDIA (it
leaves those to the driver), so this one is explicit and works the same on
every platform.

Where: ``$XRAY_PROJECTOR_CACHE_DIR``, else the user cache folder
(``platformdirs.user_cache_dir("xray_projector")``)/programs. Off:
``XRAY_PROJECTOR_NO_CACHE=1``. The key hashes the full source (headers
expanded by ``compute.opencl.device.kernel_source``), the build options, the
device and platform names and versions, and pyopencl's version, so a driver
update or an edited kernel builds anew. A cached binary the driver rejects
is removed and the program is built from source; a cache folder that cannot
be written only costs the next start its build.

Every program built here carries ``scalar_arg_dtypes``: each kernel's scalar argument
types read from its declaration in the source (``kernel_arg_dtypes``), which
``device.new_kernel`` gives pyopencl. A launch with typed arguments packs them in a few
microseconds; pyopencl's untyped path takes about 150 us for a 26-argument kernel
(measured on PoCL and NVIDIA alike), which was most of a sweep's host time per view.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

CACHE_ENV = "XRAY_PROJECTOR_CACHE_DIR"
OFF_ENV = "XRAY_PROJECTOR_NO_CACHE"

# Builds by outcome in this process, for tests and benchmarks: "hit", "miss", "off".
counts = {"hit": 0, "miss": 0, "off": 0}


def cache_dir() -> Path | None:
    """The cache folder, or None when the cache is switched off."""
    if os.environ.get(OFF_ENV, "").strip().lower() in ("1", "true", "yes", "on"):
        return None
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given)
    import platformdirs

    return Path(platformdirs.user_cache_dir("xray_projector", appauthor=False)) / "programs"


def cache_key(device, source: str, options: tuple[str, ...]) -> str:
    import pyopencl as cl

    parts = [source, "\0".join(options), device.name, device.version, device.driver_version,
             device.platform.name, device.platform.version, cl.VERSION_TEXT]
    return hashlib.sha256("\x1f".join(parts).encode("utf-8")).hexdigest()


# OpenCL C scalar types of kernel arguments -> numpy / pyopencl.cltypes dtype names.
SCALAR_TYPES = {"char": "int8", "uchar": "uint8", "short": "int16", "ushort": "uint16", "int": "int32",
                "uint": "uint32", "long": "int64", "ulong": "uint64", "float": "float32", "double": "float64"}
VECTOR_TYPE = re.compile(r"(u?(?:char|short|int|long)|float|double)(2|3|4|8|16)$")
KERNEL_DECLARATION = re.compile(r"__kernel\s+(?:__attribute__\s*\(\(.*?\)\)\s*)?void\s+(\w+)\s*\(([^)]*)\)", re.S)
COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
MEMORY_QUALIFIERS = ("__read_only", "__write_only", "__read_write", "read_only", "write_only", "read_write")


def kernel_arg_dtypes(source: str) -> dict[str, list | None]:
    """Per kernel of ``source``, its arguments' dtypes for ``Kernel.set_scalar_arg_dtypes``:
    ``None`` for a pointer, image or sampler, else the scalar's (``uint`` -> uint32, ``float4`` ->
    cltypes.float4). A kernel with an argument type not known here maps to ``None``: left
    untyped (slower launches, same results)."""
    import numpy as np
    import pyopencl.cltypes as cltypes

    def dtype(declaration: str):
        words = declaration.replace("const", " ").split()
        if "*" in declaration or any(w in MEMORY_QUALIFIERS or w.startswith("image") or w == "sampler_t"
                                     for w in words):
            return None
        name = words[-2] if len(words) >= 2 else ""
        if name in SCALAR_TYPES:
            return np.dtype(SCALAR_TYPES[name])
        if VECTOR_TYPE.match(name):
            return getattr(cltypes, name)
        raise KeyError(name)

    def signature(params: str) -> list | None:
        try:
            return [dtype(arg) for arg in params.split(",") if arg.strip()]
        except KeyError:
            return None

    text = COMMENT.sub(" ", source)
    return {name: signature(params) for name, params in KERNEL_DECLARATION.findall(text)}


def build(context, source: str, options: tuple[str, ...] = ()):
    """A built ``pyopencl.Program`` of ``source``, from the cache when it holds one, with
    ``scalar_arg_dtypes`` (``kernel_arg_dtypes(source)``)."""
    program = _build(context, source, options)
    program.scalar_arg_dtypes = kernel_arg_dtypes(source)
    return program


def _build(context, source: str, options: tuple[str, ...]):
    import pyopencl as cl

    folder = cache_dir()
    if folder is None or len(context.devices) != 1:
        counts["off"] += 1
        return cl.Program(context, source).build(options=list(options))
    device = context.devices[0]
    path = folder / f"{cache_key(device, source, tuple(options))}.bin"
    program = _from_binary(context, device, path, options)
    if program is not None:
        counts["hit"] += 1
        return program
    counts["miss"] += 1
    program = cl.Program(context, source).build(options=list(options))
    _store(path, program.get_info(cl.program_info.BINARIES)[0])
    return program


def _from_binary(context, device, path: Path, options):
    import pyopencl as cl

    try:
        binary = path.read_bytes()
    except OSError:
        return None
    try:
        return cl.Program(context, [device], [binary]).build(options=list(options))
    except (cl.Error, ValueError, RuntimeError) as exc:
        log.warning("compiled-program cache: %s was not accepted by the driver (%s); building from source",
                    path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        try:
            path.unlink()
        except OSError:
            pass
        return None


def _store(path: Path, binary: bytes) -> None:
    """Write atomically (a concurrent reader sees the whole binary or none)."""
    if not binary:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(binary)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError as exc:
        log.info("compiled-program cache: cannot write %s (%s); the next start builds again", path, exc)
