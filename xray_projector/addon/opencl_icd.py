"""Make the bundled PoCL CPU runtime findable where no system OpenCL device is usable.

The extension's CPU zip (``tools/build_extension.py --with-cpu-runtime``) also
installs the PyPI wheel ``pocl-binary-distribution``: ``libpocl-*.so`` and
``pocl.icd`` (naming that library without a folder) land in ``pyopencl/.libs/``,
hwloc and the kernel library in ``pocl_binary_distribution/.libs/``. In a plain
virtualenv pyopencl's own ICD loader (a fork of ocl-icd, ``libOpenCL-*.so`` in
the same folder) reads ``$PYOPENCL_HOME/.libs`` besides the vendors folder
(``/etc/OpenCL/vendors`` or ``OCL_ICD_VENDORS``), so PoCL shows up without help,
unless ``OCL_ICD_VENDORS`` names a missing folder (taken for a library). A Blender that has
loaded its own ``libOpenCL.so.1`` before the extension (Debian's does, through
ffmpeg) binds pyopencl's OpenCL calls to *that* loader, which ignores
``PYOPENCL_HOME`` and (with an empty vendors folder) ``OCL_ICD_FILENAMES``, but
reads ``OCL_ICD_VENDORS``, a folder of ``.icd`` files each naming a library, at
its first OpenCL call.

``setup`` runs at registration, before pyopencl is imported. On Linux, when the
bundled PoCL is installed, a child process (``probe_devices``: the ICD loader
pyopencl will use, the same environment) lists the devices OpenCL offers as
things stand. If one can run the projector (double precision,
``compute.opencl.device.has_fp64``, what ``choose_device``'s automatic choice needs),
nothing changes. Otherwise (or when the child fails: a driver that crashes or
hangs counts as none), if the system linker ``ld`` is on PATH (PoCL 3.0 links
every kernel with it and aborts the process without it), it writes ``xray_projector-pocl.icd`` naming the bundled
library by absolute path into a per-user folder (the extension's user folder,
not the read-only extension folder) and points ``OCL_ICD_VENDORS`` at it. The
device is still chosen by ``compute.opencl.device.choose_device``; this only decides
which platforms the loader sees. Nothing here imports ``bpy`` or pyopencl.
"""

from __future__ import annotations

import glob
import importlib.util
import json
import logging
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

ICD_NAME = "xray_projector-pocl.icd"
PROBE_TIMEOUT_S = 60.0

# The child: load the given ICD loader, list every platform's devices (name, type bits,
# extensions) as JSON on stdout. Plain ctypes, so it needs no pyopencl and no numpy.
PROBE = r"""
import ctypes, json, sys
from ctypes import POINTER, c_int32, c_size_t, c_uint, c_uint64, c_void_p
cl = ctypes.CDLL(sys.argv[1])
for name, args in (("clGetPlatformIDs", [c_uint, POINTER(c_void_p), POINTER(c_uint)]),
                   ("clGetPlatformInfo", [c_void_p, c_uint, c_size_t, c_void_p, POINTER(c_size_t)]),
                   ("clGetDeviceIDs", [c_void_p, c_uint64, c_uint, POINTER(c_void_p), POINTER(c_uint)]),
                   ("clGetDeviceInfo", [c_void_p, c_uint, c_size_t, c_void_p, POINTER(c_size_t)])):
    getattr(cl, name).argtypes, getattr(cl, name).restype = args, c_int32
def info(get, handle, key):
    size = c_size_t(0)
    if get(handle, key, 0, None, ctypes.byref(size)) != 0 or not size.value:
        return b""
    buf = ctypes.create_string_buffer(size.value)
    return buf.raw if get(handle, key, size.value, buf, None) == 0 else b""
text = lambda raw: raw.rstrip(b"\0").decode(errors="replace")
n = c_uint(0)
found = []
if cl.clGetPlatformIDs(0, None, ctypes.byref(n)) == 0 and n.value:
    ids = (c_void_p * n.value)()
    cl.clGetPlatformIDs(n.value, ids, None)
    for p in ids:
        m = c_uint(0)
        devices = []
        if cl.clGetDeviceIDs(p, 0xFFFFFFFF, 0, None, ctypes.byref(m)) == 0 and m.value:
            dids = (c_void_p * m.value)()
            cl.clGetDeviceIDs(p, 0xFFFFFFFF, m.value, dids, None)
            for d in dids:
                kind = info(cl.clGetDeviceInfo, d, 0x1000)  # CL_DEVICE_TYPE
                devices.append({"name": text(info(cl.clGetDeviceInfo, d, 0x102B)),  # CL_DEVICE_NAME
                                "type": int.from_bytes(kind, "little"),
                                "extensions": text(info(cl.clGetDeviceInfo, d, 0x1030))})  # CL_DEVICE_EXTENSIONS
        found.append({"platform": text(info(cl.clGetPlatformInfo, p, 0x0902)), "devices": devices})  # CL_PLATFORM_NAME
print("XRAY_OPENCL_PROBE " + json.dumps(found))
"""


class ProbeUnavailable(RuntimeError):
    """The probe could not be started at all (no Python executable to run it with)."""


@dataclass
class Outcome:
    """What ``setup`` found and did (kept in ``STATE`` for the preferences and the log)."""

    bundled: Path | None = None  # the bundled libpocl, if installed
    loader: str | None = None  # the ICD loader probed (the one pyopencl's calls will reach)
    system_devices: list = field(default_factory=list)  # names of usable devices (fp64) as things stood
    probe_error: str | None = None
    icd_file: Path | None = None  # the generated .icd, when the bundled PoCL is used
    linker: str | None = None  # the system linker the bundled PoCL links kernels with (ld), if found
    reason: str = ""

    @property
    def uses_bundled(self) -> bool:
        return self.icd_file is not None


STATE = Outcome()


def bundled_pocl(pyopencl_dir: Path | None = None) -> Path | None:
    """The libpocl that pocl-binary-distribution installs beside pyopencl (its ``.libs``
    folder), found without importing pyopencl; None when it is not installed."""
    if pyopencl_dir is None:
        try:
            spec = importlib.util.find_spec("pyopencl")
        except (ImportError, ValueError):
            return None
        if spec is None or not spec.origin:
            return None
        pyopencl_dir = Path(spec.origin).parent
    libs = sorted(glob.glob(str(Path(pyopencl_dir) / ".libs" / "libpocl*.so*")))
    return Path(libs[0]).resolve() if libs else None


def loaded_icd_loader(maps: str = "/proc/self/maps") -> str | None:
    """The path of an OpenCL ICD loader (``libOpenCL.so*``) already mapped into this
    process, other than pyopencl's own (``libOpenCL-<hash>.so``); None if there is none."""
    try:
        with open(maps, encoding="utf-8", errors="replace") as fh:
            paths = {line.split(None, 5)[5].strip() for line in fh if len(line.split(None, 5)) == 6}
    except OSError:
        return None
    for path in sorted(paths):
        if os.path.basename(path).startswith("libOpenCL.so"):
            return path
    return None


def icd_loader(pyopencl_dir: Path, maps: str = "/proc/self/maps") -> tuple[str, dict]:
    """The ICD loader pyopencl's OpenCL calls will reach, and what a child needs to see
    with it what pyopencl sees: a loader already in the process wins (its symbols come
    first), else pyopencl's own, which reads ``$PYOPENCL_HOME/.libs`` (pyopencl sets it)
    and opens the ``pocl.icd`` there by bare name, found through the RPATH of pyopencl's
    ``_cl`` module (``$ORIGIN/.libs``; in the child ``LD_LIBRARY_PATH``); else the
    system's by soname."""
    foreign = loaded_icd_loader(maps)
    if foreign:
        return foreign, {}
    libs = Path(pyopencl_dir) / ".libs"
    own = sorted(glob.glob(str(libs / "libOpenCL*.so*")))
    if own:
        path = os.environ.get("LD_LIBRARY_PATH")
        return own[0], {"PYOPENCL_HOME": str(pyopencl_dir),
                        "LD_LIBRARY_PATH": str(libs) + (f":{path}" if path else "")}
    return "libOpenCL.so.1", {}


def write_icd(folder: Path, library: Path) -> Path:
    """``folder/xray_projector-pocl.icd`` naming ``library`` by absolute path (rewritten only
    when it differs); other ``.icd`` files in the folder are removed, so the loader sees
    this one alone."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.icd"):
        if stale.name != ICD_NAME:
            stale.unlink()
    icd = folder / ICD_NAME
    text = f"{Path(library).resolve()}\n"
    if not icd.is_file() or icd.read_text(encoding="utf-8", errors="replace") != text:
        icd.write_text(text, encoding="utf-8")
    return icd


def probe_devices(loader: str, env: dict | None = None, python: str | None = None,
                  timeout: float = PROBE_TIMEOUT_S) -> list[dict]:
    """The platforms and devices ``loader`` offers in a child process with ``env``:
    ``[{"platform", "devices": [{"name", "type", "extensions"}]}]``. Raises RuntimeError
    when the child fails (a driver that crashes or hangs counts as none), ProbeUnavailable
    when it cannot be started."""
    python = python or sys.executable
    try:
        proc = subprocess.run([python, "-I", "-c", PROBE, loader], capture_output=True, text=True,
                              env=dict(os.environ if env is None else env), timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"the OpenCL probe did not finish in {timeout:.0f} s") from None
    except OSError as exc:
        raise ProbeUnavailable(f"cannot run the OpenCL probe with {python}: {exc}") from None
    for line in proc.stdout.splitlines():
        if line.startswith("XRAY_OPENCL_PROBE "):
            return json.loads(line[len("XRAY_OPENCL_PROBE "):])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise RuntimeError(f"the OpenCL probe failed (exit {proc.returncode}): {tail}")


def usable_devices(platforms: list[dict]) -> list[str]:
    """Names of the probed devices the automatic device choice could pick (double precision)."""
    from ..compute.opencl.device import has_fp64

    return [d["name"] for p in platforms for d in p.get("devices", []) if has_fp64(d.get("extensions", ""))]


def setup(folder, env=None, *, bundled: Path | None | bool = True, loader: tuple | None | bool = True,
          probe=probe_devices, platform: str = sys.platform) -> Outcome:
    """Point the ICD loader at the bundled PoCL when no device is usable as things stand.

    ``folder``: a writable folder for the generated .icd (a Path, or a callable giving one,
    called only when it is needed). ``env``: the environment to read and change
    (os.environ). ``bundled``: True to look for it (``bundled_pocl``), or the library path.
    ``loader``: True to look it up (``icd_loader``), or ``(path, extra_env)``. Returns the
    outcome, also kept in ``STATE``.
    """
    env = os.environ if env is None else env
    outcome = Outcome()
    if not platform.startswith("linux"):
        outcome.reason = "not Linux: no bundled CPU runtime"
        return _keep(outcome)
    outcome.bundled = bundled_pocl() if bundled is True else (Path(bundled) if bundled else None)
    if outcome.bundled is None:
        outcome.reason = "no bundled PoCL"
        return _keep(outcome)
    # PoCL 3.0 links each kernel with the system's ld (binutils); without it the first
    # build aborts the whole process, so the bundled PoCL is only offered with a linker.
    outcome.linker = shutil.which("ld", path=env.get("PATH", os.defpath))
    if outcome.linker is None:
        log.warning("the bundled PoCL CPU runtime needs the system linker ld (binutils), which is not on PATH")
    arranged = _arranged(env.get("OCL_ICD_VENDORS"), outcome.bundled)
    if arranged is not None:  # an earlier setup in this process (or its parent) chose the bundled PoCL
        outcome.icd_file, outcome.reason = arranged, "OCL_ICD_VENDORS already names the bundled PoCL"
        return _keep(outcome)
    path, extra = icd_loader(outcome.bundled.parent.parent) if loader is True else (loader or ("libOpenCL.so.1", {}))
    outcome.loader = path
    try:
        outcome.system_devices = usable_devices(probe(path, dict(env, **extra)))
    except ProbeUnavailable as exc:
        outcome.probe_error = str(exc)
        listed = vendors_icds(env)
        if listed:  # no way to ask: trust the drivers the vendors folder lists
            outcome.reason = f"{exc}; the vendors folder lists {', '.join(listed)}"
            return _keep(outcome)
    except (RuntimeError, ValueError) as exc:
        outcome.probe_error = str(exc)
    if outcome.system_devices:
        outcome.reason = f"usable OpenCL device(s): {', '.join(outcome.system_devices)}"
        return _keep(outcome)
    if outcome.linker is None:
        outcome.reason = "no usable OpenCL device; the bundled PoCL is left out: no linker ld"
        return _keep(outcome)
    target = Path(folder() if callable(folder) else folder)
    outcome.icd_file = write_icd(target, outcome.bundled)
    env["OCL_ICD_VENDORS"] = str(target)
    outcome.reason = "no usable OpenCL device" + (f" ({outcome.probe_error})" if outcome.probe_error else "")
    log.info("using the bundled PoCL CPU runtime (%s): OCL_ICD_VENDORS=%s", outcome.reason, target)
    return _keep(outcome)


def vendors_icds(env) -> list[str]:
    """The .icd files of the vendors folder an ICD loader reads (``OCL_ICD_VENDORS``, else
    /etc/OpenCL/vendors)."""
    folder = Path(env.get("OCL_ICD_VENDORS") or "/etc/OpenCL/vendors")
    return sorted(p.name for p in folder.glob("*.icd")) if folder.is_dir() else []


def _arranged(vendors: str | None, library: Path) -> Path | None:
    """The generated .icd when ``vendors`` is a folder that holds it alone, naming ``library``."""
    if not vendors or not os.path.isdir(vendors):
        return None
    icds = sorted(Path(vendors).glob("*.icd"))
    if [p.name for p in icds] != [ICD_NAME]:
        return None
    text = icds[0].read_text(encoding="utf-8", errors="replace").strip()
    return icds[0] if text == str(Path(library).resolve()) else None


def _keep(outcome: Outcome) -> Outcome:
    global STATE
    STATE = outcome
    return outcome
