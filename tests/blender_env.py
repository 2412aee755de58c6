"""A throw-away Blender environment for the add-on tests (``bpy`` from PyPI).

Importing this module points ``BLENDER_USER_*`` at a temporary folder *before*
``bpy`` is imported, registers a local extension repository "xray_dev" there
and symlinks the package folder ``xray_projector/`` into it, so
``bl_ext.xray_dev.xray_projector`` is the add-on under test. ``bpy`` is
imported once per process; test modules that need a fresh process (the
installed-zip test) run their body in a subprocess.

    import blender_env
    bpy = blender_env.bpy
    blender_env.enable()              # register the add-on (idempotent)
    blender_env.reset()               # empty scene: read_homefile(use_empty=True)
"""

from __future__ import annotations

import atexit
import importlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REPO_NAME = "xray_dev"
ADDON_MODULE = f"bl_ext.{REPO_NAME}.xray_projector"

if "bpy" in sys.modules and not os.environ.get("XRAY_TEST_BLENDER_HOME"):
    raise RuntimeError("tests/blender_env.py must be imported before bpy")

if os.environ.get("XRAY_TEST_BLENDER_HOME"):
    HOME = Path(os.environ["XRAY_TEST_BLENDER_HOME"])
    _owned = False
else:
    HOME = Path(tempfile.mkdtemp(prefix="xray_blender_"))
    os.environ["XRAY_TEST_BLENDER_HOME"] = str(HOME)
    _owned = True
for _kind in ("EXTENSIONS", "CONFIG", "SCRIPTS", "DATAFILES"):
    os.environ[f"BLENDER_USER_{_kind}"] = str(HOME / _kind.lower())
    (HOME / _kind.lower()).mkdir(parents=True, exist_ok=True)

import bpy  # noqa: E402  (after the environment is set)
import addon_utils  # noqa: E402

def _cleanup():
    link = HOME / "dev_repo" / "xray_projector"
    if link.is_symlink():
        link.unlink()  # never walk into the repository
    shutil.rmtree(HOME, ignore_errors=True)


if _owned:
    atexit.register(_cleanup)

DEV_DIR = HOME / "dev_repo"


def _ensure_repo():
    prefs = bpy.context.preferences
    for repo in prefs.extensions.repos:
        if repo.module == REPO_NAME:
            return repo
    DEV_DIR.mkdir(parents=True, exist_ok=True)
    link = DEV_DIR / "xray_projector"
    if not link.exists():
        link.symlink_to(ROOT / "xray_projector", target_is_directory=True)
    return prefs.extensions.repos.new(name=REPO_NAME, module=REPO_NAME, custom_directory=str(DEV_DIR), source="USER")


def enable():
    """Enable the add-on from the dev repository; returns its module."""
    _ensure_repo()
    if ADDON_MODULE not in bpy.context.preferences.addons:
        module = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=_raise)
        if module is None:
            raise RuntimeError(f"could not enable {ADDON_MODULE}")
    return sys.modules[ADDON_MODULE]


def disable():
    addon_utils.disable(ADDON_MODULE, default_set=True, handle_error=_raise)


def _raise(exc):
    raise exc


def addon_module(name: str = ""):
    """A submodule of the enabled add-on, e.g. ``addon_module("addon.api")``."""
    enable()
    return importlib.import_module(f"{ADDON_MODULE}.{name}" if name else ADDON_MODULE)


def reset():
    """An empty scene (extensions stay enabled); frame 1, metric units."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def nurbs_sphere(radius_m: float = 0.05, location=(0.0, 0.0, 0.0), name: str = "Sphere"):
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=radius_m, location=location)
    ob = bpy.context.object
    ob.name = name
    return ob


def small_geometry(scene, width=48, height=40, pixel_mm=4.0, views=4):
    """A small detector seeing a 0.1 m object whole (SID 800, SDD 1200 mm)."""
    props = scene.xray
    props.detector_width = width
    props.detector_height = height
    props.pixel_size = (pixel_mm, pixel_mm)  # mm whatever the unit scale
    props.views = views
    return props
