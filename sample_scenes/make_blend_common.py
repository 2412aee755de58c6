"""Shared by make_blend_*.py and sweep_heart_rates.py: get the add-on, build a .blend.

Works inside Blender (``blender -b -P script.py``: uses the enabled
extension, else this checkout) and with ``bpy`` from PyPI (``python
script.py``: registers this checkout's add-on by hand).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent


def script_args() -> list:
    """Arguments after ``--`` inside Blender, else after the script name."""
    argv = sys.argv
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    return argv[1:] if not bpy.app.binary_path or Path(argv[0]).suffix == ".py" else []


def load_addon():
    """The X-ray Projector package, registered (an enabled extension or this checkout)."""
    for name, module in list(sys.modules.items()):
        if name.startswith("bl_ext.") and name.endswith(".xray_projector") and hasattr(module, "register"):
            return module
    module = sys.modules.get("xray_projector")
    if module is None:
        spec = importlib.util.spec_from_file_location(
            "xray_projector", ROOT / "xray_projector" / "__init__.py",
            submodule_search_locations=[str(ROOT / "xray_projector")]
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules["xray_projector"] = module
        spec.loader.exec_module(module)
    if not hasattr(bpy.types.Scene, "xray"):
        module.register()
        # unregister before Python exits: bpy from PyPI crashes on exit with classes registered by hand
        import atexit

        atexit.register(module.unregister)
    return module


def make_blend(scene_file: Path, blend_file: Path, title: str) -> Path:
    """Import ``scene_file`` into an empty scene and save it as ``blend_file``."""
    package = load_addon()
    importer = importlib.import_module(f"{package.__name__}.addon.import_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.name = title
    scene.render.fps = 24
    scene.unit_settings.system = "METRIC"
    scene.unit_settings.length_unit = "MILLIMETERS"
    objects = importer.import_scene(scene_file, scene)
    blend_file.parent.mkdir(parents=True, exist_ok=True)
    if blend_file.exists():
        blend_file.unlink()  # no .blend1 backup beside the committed file
    bpy.ops.wm.save_as_mainfile(filepath=str(blend_file), compress=True)
    print(f"wrote {blend_file}: {len(objects)} objects from {scene_file.name}")
    return blend_file


def blend_script_main(stem: str, title: str) -> int:
    """The body of a make_blend_*.py script: ``[out.blend]`` (default ``<stem>.blend`` here) from
    ``<stem>.json``, which ``make_<stem>.py`` writes first if it is missing."""
    args = script_args()
    out = Path(args[0]) if args else HERE / f"{stem}.blend"
    source = HERE / f"{stem}.json"
    if not source.exists():
        importlib.import_module(f"make_{stem}").main([str(source)])
    make_blend(source, out, title)
    return 0
