"""``blender -b file.blend -c xray_projector render --out DIR [--views N] [--frames A:B]``.

Registered with ``bpy.utils.register_cli_command`` when the extension is
enabled; ``main(argv)`` returns the exit status (0 success, 1 a render,
scene, device or output error, 2 bad arguments). Messages go to stderr as
``xray_projector: error: ...``; no tracebacks. ``render`` first fits the
geometry to the objects when the scene's geometry was never set (as the
render button does, ``placement.auto_fit``).
"""

from __future__ import annotations

import argparse
import sys

COMMAND = "xray_projector"


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _Usage(message)


class _Usage(Exception):
    pass


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog=f"blender -b FILE.blend -c {COMMAND}", description="X-ray projections of the Blender scene")
    sub = p.add_subparsers(dest="command", metavar="{render,export,devices}")
    r = sub.add_parser("render", help="render the scene's X-ray views into EXR files")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--views", type=_positive, help="number of views (default: the scene's setting)")
    r.add_argument("--frames", help="frame range A:B (or one frame A); a scene in time mode Current then renders "
                                    "every frame (refused with --time-mode current)")
    r.add_argument("--time-mode", choices=("current", "sweep", "every-frame"), help="default: the scene's setting")
    r.add_argument("--outputs", help="comma-separated: line_integral,intensity,path_length,object_path_length,label")
    r.add_argument("--device", help="OpenCL device: P:D or part of its name")
    r.add_argument("--scene", help="scene name (default: the active scene)")
    r.add_argument("--overwrite", action="store_true", help="replace existing files")
    r.add_argument("--no-preview", action="store_true", help="skip the PNG previews")
    e = sub.add_parser("export", help="write the scene file (JSON + .npy) for rendering without Blender")
    e.add_argument("--out", required=True, help="scene file path (.json)")
    e.add_argument("--views", type=_positive)
    e.add_argument("--frames")
    e.add_argument("--time-mode", choices=("current", "sweep", "every-frame"))
    e.add_argument("--scene")
    sub.add_parser("devices", help="list OpenCL devices")
    return p


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of at least 1, found {text!r}")
    return value


def _outputs(text: str) -> tuple:
    from .setting_table import OUTPUTS

    names = tuple(o.strip() for o in text.split(",") if o.strip())
    unknown = [name for name in names if name not in OUTPUTS]
    if unknown or not names:
        raise _Usage(f"--outputs: unknown output {unknown[0]!r} (known: {','.join(OUTPUTS)})" if unknown
                     else f"--outputs: give at least one of {','.join(OUTPUTS)}")
    return names


def _err(message: str) -> None:
    print(f"{COMMAND}: error: {message}", file=sys.stderr)


def _overrides(args, scene) -> dict:
    from .api import parse_frames

    out = {}
    if args.views is not None:
        out["views"] = args.views
    if args.time_mode:
        out["time_mode"] = args.time_mode.upper().replace("-", "_")
    if args.frames:
        from .settings import SettingsError

        try:
            out["frames"] = parse_frames(args.frames)
        except SettingsError as exc:
            raise _Usage(str(exc)) from None
        if out["frames"][1] < out["frames"][0]:
            raise _Usage(f"--frames {args.frames}: the range ends before it starts")
        if args.time_mode == "current":
            raise _Usage("--frames needs --time-mode sweep or every-frame: time mode current renders the "
                         "current frame only")
        current = getattr(getattr(scene, "xray", None), "time_mode", "CURRENT")
        if not args.time_mode and current == "CURRENT":
            out["time_mode"] = "EVERY_FRAME"
            print(f"{COMMAND}: --frames with the scene's time mode Current Frame: rendering every frame "
                  f"(time mode every-frame)", file=sys.stderr)
    return out


def _scene(name):
    import bpy

    if name is None:
        return bpy.context.scene
    scene = bpy.data.scenes.get(name)
    if scene is None:
        raise _Usage(f"no scene named {name!r} (scenes: {', '.join(s.name for s in bpy.data.scenes)})")
    return scene


def main(argv=None) -> int:
    from ..compute.errors import OutputError, XrayError
    from .job import user_message

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser().parse_args(argv)
        if args.command is None:
            raise _Usage("give a command: render, export or devices")
        if args.command == "devices":
            from .preferences import probe

            devices, error = probe(force=True, log_error=False)  # the error line below says it once
            if error:
                _err(error)
                return 1
            for d in devices:
                print(f"{d.spec}  {d.name} ({d.platform}, {d.kind}{'' if d.fp64 else ', no fp64'})")
            return 0
        scene = _scene(args.scene)
        overrides = _overrides(args, scene)
        if args.command == "export":
            from .api import export_scene

            path = export_scene(scene, args.out, **overrides)
            print(f"{COMMAND}: wrote {path}")
            return 0
        from .api import render_scene
        from .placement import auto_fit

        if args.outputs:
            overrides["outputs"] = _outputs(args.outputs)
        fitted = auto_fit(scene)
        if fitted:
            print(f"{COMMAND}: {fitted.removeprefix('X-ray: ')}", file=sys.stderr)
        if args.device:
            overrides["device"] = args.device
        from ..compute.cli import Progress

        reading, progress = Progress("reading the scene at view time"), Progress("rendering view")
        try:
            result = render_scene(
                scene, out_dir=args.out, overwrite=args.overwrite, previews=not args.no_preview,
                update_images=False, write_files=True, return_arrays=False, progress=progress,
                reading_progress=reading, **overrides,
            )
        finally:
            reading.close()
            progress.close()
        for warning in result.warnings:
            print(f"{COMMAND}: warning: {warning}", file=sys.stderr)
        views = result.scene.geometry.views
        print(f"{COMMAND}: rendered {views} views, wrote {len(result.files)} files to {args.out}")
        return 0
    except _Usage as exc:
        _err(str(exc))
        return 2
    except OutputError as exc:
        _err(str(exc))
        return 1
    except XrayError as exc:
        _err(user_message(exc, panel=False))
        return 1
    except Exception as exc:  # a bug: say what, without a traceback
        _err(f"{type(exc).__name__}: {exc}")
        return 1


_handle = None


def register():
    global _handle
    import bpy

    if hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command(COMMAND, main)


def unregister():
    global _handle
    import bpy

    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
