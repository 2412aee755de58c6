"""Add-on preferences: the OpenCL device, and what to do when there is none.

At registration, before pyopencl is imported, ``arrange_opencl`` lets the ICD
loader find the bundled PoCL CPU runtime of the extension's CPU zip where no
system device is usable (addon/opencl_icd.py). The device list is probed once
(pyopencl's platform query) and cached; "Refresh" probes again. With no OpenCL
platform the preferences, the render panel and the log say so and name the fix
(``compute.opencl.device.install_hint``).
"""

import logging
import sys
from pathlib import Path

import bpy
from bpy.props import EnumProperty

from . import opencl_icd

log = logging.getLogger(__name__)

ADDON_ID = __package__.rpartition(".")[0]  # the extension's module, e.g. bl_ext.user_default.xray_projector
VENDORS_FOLDER = "opencl_vendors"  # in the extension's user folder: the generated .icd for the bundled PoCL

# (devices: list of compute.opencl.device.DeviceInfo, error message or None, the error last logged)
_status: dict = {"probed": False, "devices": [], "error": None, "logged": None}
_keep_alive: list = []
_device_items: list = [("AUTO", "Automatic", "First GPU with double precision, else the first such device")]


def probe(force: bool = False, log_error: bool = True) -> tuple[list, str | None]:
    """The OpenCL devices, or an error message naming the fix (cached). An error is logged
    once, not at every probe (panels probe as they draw), unless ``log_error`` is False (a
    caller that prints it itself); once devices are found, the next error is logged again."""
    if _status["probed"] and not force:
        return _status["devices"], _status["error"]
    from ..compute.errors import DeviceError

    devices, error = [], None
    try:
        from ..compute.opencl.device import list_devices

        devices = list_devices()
    except DeviceError as exc:
        error = str(exc)
    except Exception as exc:  # a broken driver may raise anything from pyopencl
        error = f"OpenCL failed: {exc}"
    if error:
        error = friendly_device_error(error)
    _status.update(probed=True, devices=devices, error=error)
    if error and log_error and _status["logged"] != error:
        log.error("%s", error)
        _status["logged"] = error
    elif not error:
        _status["logged"] = None
    items = [
        (d.spec, f"{d.name} ({d.platform})", f"{d.kind}, {d.memory_mb} MB{'' if d.fp64 else ', no double precision'}")
        for d in devices
    ]
    _keep_alive.extend(items)  # Blender keeps pointers into the strings of earlier item lists
    _device_items[1:] = items
    return devices, error


def friendly_device_error(message: str) -> str:
    """The engine's device message, with the fix for Blender users when no platform exists."""
    if "no OpenCL platform" in message:
        from ..compute.opencl.device import install_hint

        state = opencl_icd.STATE
        cpu_zip = "offer" if state.bundled is None else "needs-linker" if state.linker is None else "installed"
        hint = install_hint(blender=True, cpu_zip=cpu_zip)
        if state.uses_bundled:
            hint += f" (the bundled PoCL CPU runtime, {state.bundled}, gave no platform either)"
        return f"{hint}."
    return message


def vendors_folder() -> Path:
    """A per-user writable folder for the generated .icd: the extension's user folder
    (``bpy.utils.extension_path_user``), or Blender's user config folder for a legacy add-on."""
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path=VENDORS_FOLDER, create=True))
    except (ValueError, AttributeError):
        return Path(bpy.utils.user_resource("CONFIG", path=f"xray_projector/{VENDORS_FOLDER}", create=True))


def wheels_site_packages() -> Path:
    """Where Blender installs the wheels of extensions (the CPU zip's PoCL among them)."""
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    return Path(bpy.utils.user_resource("EXTENSIONS"), ".local", "lib", version, "site-packages")


def arrange_opencl() -> opencl_icd.Outcome:
    """Before pyopencl is first imported: the bundled PoCL (installed from this extension's
    wheels, not a copy elsewhere on sys.path) where no OpenCL device is usable as things stand."""
    try:
        bundled = opencl_icd.bundled_pocl(wheels_site_packages() / "pyopencl")
        outcome = opencl_icd.setup(vendors_folder, bundled=bundled)
    except Exception as exc:  # never keep the add-on from registering
        log.warning("could not check for the bundled OpenCL CPU runtime: %s", exc)
        return opencl_icd.STATE
    log.debug("OpenCL: %s", outcome.reason)
    return outcome


def _items(self, context):
    probe()
    return _device_items


def preferences():
    addon = bpy.context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def device_from_preferences() -> str | None:
    prefs = preferences()
    if prefs is None:
        return None
    try:
        spec = prefs.device
    except (TypeError, ValueError):
        return None
    return None if spec in ("", "AUTO") else spec


class XRAY_PROJECTOR_OT_refresh_devices(bpy.types.Operator):
    bl_idname = "xray_projector.refresh_devices"
    bl_label = "Refresh OpenCL Devices"
    bl_description = "Look for OpenCL platforms and devices again"

    def execute(self, context):
        devices, error = probe(force=True)
        if error:
            self.report({"ERROR"}, error)
            return {"CANCELLED"}
        self.report({"INFO"}, f"X-ray Projector: {len(devices)} OpenCL device(s)")
        return {"FINISHED"}


class XrayProjectorPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    device: EnumProperty(name="OpenCL Device", description="Device the projector runs on", items=_items)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        if opencl_icd.STATE.uses_bundled:
            layout.label(text="No usable system OpenCL device: using the bundled PoCL CPU runtime",
                         icon="INFO")
        if not draw_opencl_check(layout):
            row = layout.row(align=True)
            row.prop(self, "device")
            row.operator(XRAY_PROJECTOR_OT_refresh_devices.bl_idname, text="", icon="FILE_REFRESH")


def draw_opencl_check(layout) -> str | None:
    """Probe OpenCL (cached); with no usable device, draw the notice naming the fix.

    Returns the probe's error message, None when there is a device.
    """
    error = probe()[1]
    if error:
        draw_no_opencl(layout, error)
    return error


def draw_no_opencl(layout, error: str):
    box = layout.box()
    col = box.column(align=True)
    col.label(text="No usable OpenCL device", icon="ERROR")
    for line in _wrap(error, 70):
        col.label(text=line)
    col.operator(XRAY_PROJECTOR_OT_refresh_devices.bl_idname, icon="FILE_REFRESH")


def _wrap(text: str, width: int) -> list:
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    if line:
        lines.append(line)
    return lines


CLASSES = (XRAY_PROJECTOR_OT_refresh_devices, XrayProjectorPreferences)


def _startup_probe():
    """Look for OpenCL once the UI is up, so a missing driver shows in the log at startup."""
    probe()
    return None


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register():
    arrange_opencl()  # first: nothing has imported pyopencl or called OpenCL yet
    _register_classes()
    if not bpy.app.background:
        bpy.app.timers.register(_startup_probe, first_interval=2.0)


def unregister():
    if bpy.app.timers.is_registered(_startup_probe):
        bpy.app.timers.unregister(_startup_probe)
    _unregister_classes()
