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
"""

from __future__ import annotations

import hashlib
import logging
import os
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


def build(context, source: str, options: tuple[str, ...] = ()):
    """A built ``pyopencl.Program`` of ``source``, from the cache when it holds one."""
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
