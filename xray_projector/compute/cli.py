"""The command line: ``python -m xray_projector {devices,render} ...``.

Every error a user can cause (``XrayError``) is printed as one line,
``xray_projector: error: <message>``, without a traceback. Exit codes:
0 success, 1 the work could not be done (no OpenCL device, output not
writable, rendering failed), 2 bad input (arguments or scene file), 130
interrupted (SIGINT), 143 terminated (SIGTERM): both stop after the chunks
being rendered, keep the whole view files written so far and write no
half file (``render --resume`` completes the sweep).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from contextlib import contextmanager

from .._version import __version__
from .opencl.device import INSTALL_HINT
from .errors import DeviceError, SceneError, XrayError

PROG = "xray_projector"
EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
OUTPUT_KINDS = ("line_integral", "intensity", "path_length", "cosine_weighted", "object_path_length", "label", "counts")
IMAGING_ONLY = ("counts",)  # outputs of the detector model: scenes with imaging settings only


class UsageError(XrayError):
    """A command-line argument is malformed (exit code 2)."""


class Terminated(BaseException):
    """SIGTERM, raised in the main thread as KeyboardInterrupt is for SIGINT, so that a sweep
    stops the same way (compute/sweeps/local.py: finish the chunks being written, no half file)."""


EXIT_INTERRUPTED = {KeyboardInterrupt: (130, "interrupted"), Terminated: (143, "terminated (SIGTERM)")}


class _OneLineParser(argparse.ArgumentParser):
    """argparse with its errors as one line (no usage block), like every other error here."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{PROG}: error: {one_line(message)} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog=PROG,
        description="Simulate x-ray projections of a scene file with OpenCL.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="print more detail on stderr")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True

    devices = commands.add_parser("devices", help="list OpenCL platforms and devices")
    devices.set_defaults(handler=_cmd_devices)

    render = commands.add_parser(
        "render",
        help="render the views of a scene file into EXR files",
        description="Render SCENE.json into DIR: view_NNNN.exr per view, preview_NNNN.png, geometry.json.",
        epilog="DIR always holds one consistent render: geometry.json is written last, after every view, so a folder "
        "without it is unfinished and holds whole files only; SIGINT and SIGTERM stop after the chunks being "
        "written (exit 130, 143). Memory holds a few views at a time, whatever their number (docs/sweeps.md).",
    )
    render.add_argument("scene", metavar="SCENE.json", help="scene file (docs/scene-format.md)")
    render.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    render.add_argument(
        "--device",
        metavar="SPEC",
        default=None,
        help="OpenCL device: 'platform:device' indices (see the devices command) or part of its name; "
        "default: $XRAY_PROJECTOR_DEVICE, else the first GPU with double precision, else the first device with it; "
        "several, comma-separated, share the views",
    )
    render.add_argument(
        "--views", metavar="A:B", default=None, help="render views A to B-1 (Python slice, e.g. 0:4, 5, 3:, :2, 0:8:2)"
    )
    render.add_argument("--strategy", choices=("auto", "local", "global"), default="auto",
                        help="work distribution on the device (auto: local on a GPU, global on a CPU; same images)")
    render.add_argument(
        "--outputs",
        metavar="LIST",
        default="line_integral",
        help=f"comma-separated outputs among {', '.join(OUTPUT_KINDS)} (default: line_integral; "
        f"{', '.join(IMAGING_ONLY)}: scenes with imaging settings only)",
    )
    existing = render.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true",
                          help="replace the render DIR holds: its files are removed before the first new one is written")
    existing.add_argument("--resume", action="store_true",
                          help="complete the sweep DIR holds (same scene and outputs): render only the views without "
                          "a whole file; geometry.json and the previews then cover the recorded views and --views")
    render.add_argument("--no-preview", action="store_true", help="do not write PNG previews")
    render.set_defaults(handler=_cmd_render)

    export = commands.add_parser(
        "export-geometry",
        help="write the scene's geometry for reconstruction toolkits (ASTRA, LEAP, TIGRE, CIL, RTK)",
        description="Write into DIR what ASTRA (astra_cone_vec.txt), LEAP (leap_modular_beam.npz), TIGRE "
        "(tigre_geometry.json), CIL (cil_geometry.json) and, for a circular or helical sweep, RTK (rtk_geometry.xml) "
        "need to reconstruct the views of SCENE.json (docs/scene-format.md).",
    )
    export.add_argument("scene", metavar="SCENE.json", help="scene file (docs/scene-format.md)")
    export.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    export.add_argument("--overwrite", action="store_true", help="replace files of those names in DIR")
    export.set_defaults(handler=_cmd_export_geometry)

    dicom = commands.add_parser(
        "dicom", help="write a finished render folder's views as one multi-frame DICOM XA file (needs pydicom)",
        description="Write the views of render folder DIR (its geometry.json and view EXRs) as one multi-frame "
        "DICOM X-ray angiographic file with the geometry in the standard tags and the 3x4 matrices in a private "
        "block (docs/scene-format.md, DICOM).")
    dicom.add_argument("folder", metavar="DIR", help="a finished render folder")
    dicom.add_argument("--out", required=True, metavar="FILE.dcm", help="the DICOM file to write")
    dicom.add_argument("--channel", default="line_integral", help="the EXR channel to store (default: line_integral)")
    dicom.add_argument("--frame-time", type=float, default=100.0, metavar="MS",
                       help="Frame Time, ms between frames (default: 100)")
    dicom.add_argument("--overwrite", action="store_true", help="replace FILE.dcm if it exists")
    dicom.set_defaults(handler=_cmd_dicom)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed its one line ("xray_projector: error: ...") or --help
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    try:
        with _log_to_stderr(args.verbose), _sigterm_raises():
            return args.handler(args)
    except (SceneError, UsageError) as exc:
        return _fail(exc, EXIT_BAD_INPUT)
    except XrayError as exc:
        return _fail(exc, EXIT_FAILURE)
    except (KeyboardInterrupt, Terminated) as exc:
        code, what = EXIT_INTERRUPTED[type(exc)]
        print(f"{PROG}: {what}; the view files written are whole, geometry.json is not written "
              "(render --resume completes the sweep)", file=sys.stderr)
        return code


@contextmanager
def _log_to_stderr(verbose: bool):
    """The package's log lines on this call's stderr, one line each, while the block runs."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{PROG}: %(levelname)s: %(message)s"))
    package = logging.getLogger(PROG)
    saved = package.level, package.propagate
    package.addHandler(handler)
    package.setLevel(logging.INFO if verbose else logging.WARNING)
    package.propagate = False  # printed here once, not again by handlers of the root logger
    try:
        yield
    finally:
        package.removeHandler(handler)
        package.setLevel(saved[0])
        package.propagate = saved[1]


@contextmanager
def _sigterm_raises():
    """SIGTERM raises ``Terminated`` in the main thread while the block runs (a second one is
    ignored, so that it cannot break the first one's clean-up); the old handler comes back."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def one_line(text) -> str:
    """``text`` with line breaks and other unprintable characters escaped (``\\n``): a path or
    spec a user typed must not split an error message over several lines."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in str(text))


def _fail(exc: Exception, code: int) -> int:
    print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
    return code


# --------------------------------------------------------------------------- devices


def _device_fields(entry) -> tuple[str, ...]:
    """(spec, platform, device, type, fp64, memory) of one ``list_devices`` entry."""
    if isinstance(entry, dict):
        get = entry.get
    elif isinstance(entry, (tuple, list)) and not hasattr(entry, "_fields"):
        platform, device, kind, spec = (list(entry) + [""] * 4)[:4]
        return str(spec), str(platform), str(device), str(kind), "", ""
    else:
        def get(key, default=None):
            return getattr(entry, key, default)
    fp64 = get("fp64")
    memory = get("memory_mb")
    return (
        str(get("spec", "")),
        str(get("platform", "")),
        str(get("name", "")),
        str(get("kind", "")),
        "" if fp64 is None else ("yes" if fp64 else "no"),
        "" if memory is None else f"{memory} MiB",
    )


def _cmd_devices(args) -> int:
    from .opencl.device import list_devices

    try:
        entries = list(list_devices())
    except DeviceError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        if "pocl" not in str(exc):
            print(f"{PROG}: {INSTALL_HINT}", file=sys.stderr)
        return EXIT_FAILURE
    if not entries:
        print(f"{PROG}: error: {INSTALL_HINT}", file=sys.stderr)
        return EXIT_FAILURE
    rows = [_device_fields(e) for e in entries]
    header = ("SPEC", "PLATFORM", "DEVICE", "TYPE", "FP64", "MEMORY")
    widths = [max(len(r[k]) for r in rows + [header]) for k in range(len(header))]
    for row in [header] + rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
    print("\nChoose one with --device SPEC (or part of its name) or the environment variable XRAY_PROJECTOR_DEVICE.", file=sys.stderr)
    return EXIT_OK


# --------------------------------------------------------------------------- render


def parse_views(text: str | None, count: int) -> list[int]:
    """Scene view indices selected by ``--views`` (a Python slice or one index)."""
    if text is None:
        return list(range(count))
    parts = text.split(":")
    try:
        numbers = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise UsageError(f"--views {text!r}: expected A:B, A:B:STEP or one index, with integers") from None
    if len(numbers) == 1:
        index = numbers[0]
        if index is None:
            raise UsageError("--views is empty")
        if not -count <= index < count:
            raise UsageError(f"--views {text}: the scene has views 0 to {count - 1}")
        return [index % count]
    if len(numbers) > 3:
        raise UsageError(f"--views {text!r}: expected A:B or A:B:STEP")
    if len(numbers) == 3 and numbers[2] == 0:
        raise UsageError(f"--views {text!r}: the step must not be 0")
    for n in numbers[:2]:
        if n is not None and not -count <= n <= count:
            raise UsageError(f"--views {text}: the scene has views 0 to {count - 1}")
    views = list(range(count))[slice(*numbers)]
    if not views:
        raise UsageError(f"--views {text} selects no view (the scene has views 0 to {count - 1})")
    return views


def parse_outputs(text: str) -> tuple[str, ...]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError("--outputs is empty")
    unknown = [n for n in names if n not in OUTPUT_KINDS]
    if unknown:
        raise UsageError(f"--outputs: unknown output {unknown[0]!r} (known: {', '.join(OUTPUT_KINDS)})")
    return tuple(dict.fromkeys(names))


class Progress:
    """Progress lines on stderr, at most a few per second (carriage returns on a terminal)."""

    def __init__(self, what: str, stream=None, interval: float = 0.5):
        self.what = what
        self.stream = stream or sys.stderr
        self.interval = interval
        self.last = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.open_line = False

    def __call__(self, *args, **kwargs) -> None:
        """Accepts ``(done, total[, message])`` or ``(fraction[, message])``."""
        numbers = [a for a in args if isinstance(a, (int, float)) and not isinstance(a, bool)]
        message = next((a for a in args if isinstance(a, str)), kwargs.get("message", ""))
        if len(numbers) >= 2 and numbers[1]:
            done, total = numbers[0], numbers[1]
            text = f"{self.what} {done}/{total}"
            finished = done >= total
        elif numbers:
            text = f"{self.what} {100.0 * numbers[0]:.0f}%"
            finished = numbers[0] >= 1.0
        else:
            text, finished = self.what, False
        if message:
            text += f" ({message})"
        now = time.monotonic()
        if not finished and now - self.last < self.interval:
            return
        self.last = now
        if self.tty:
            self.stream.write(f"\r{PROG}: {text}\033[K")
            self.open_line = not finished
            if finished:
                self.stream.write("\n")
        else:
            self.stream.write(f"{PROG}: {text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.open_line:
            self.stream.write("\n")
            self.stream.flush()
            self.open_line = False


def _cmd_render(args) -> int:
    from .loading import load_scene

    outputs = parse_outputs(args.outputs)
    scene = load_scene(args.scene)
    needs_imaging = [name for name in outputs if name in IMAGING_ONLY]
    if needs_imaging and scene.imaging is None:
        raise UsageError(f"--outputs {needs_imaging[0]}: {args.scene} has no imaging settings (spectrum, detector, n0 "
                         "or seed; docs/physics.md), so there is no detector model to count photons")
    views = parse_views(args.views, scene.geometry.views)
    return _render_and_write(args, scene, views, outputs, not args.no_preview)


def _cmd_export_geometry(args) -> int:
    from .loading import load_scene

    written = write_toolkit_files(load_scene(args.scene).geometry, args.out, args.overwrite)
    print(f"{PROG}: wrote {', '.join(path.name for path in written)} into {args.out}", file=sys.stderr)
    return EXIT_OK


def write_toolkit_files(geometry, out, overwrite: bool = False) -> list:
    """Every toolkit geometry file that fits ``geometry`` into the folder ``out`` (made if missing),
    atomically, after checking every target; a warning for each left out. Returns the paths."""
    from .io.files import atomic_write, bytes_writer, check_output_targets
    from .reconstruction.toolkits import toolkit_files

    files, left_out = toolkit_files(geometry)
    folder = check_output_targets(out, list(files), overwrite=overwrite, create=True)
    written = [atomic_write(folder / name, bytes_writer(data), overwrite=overwrite) for name, data in files.items()]
    for name, why in left_out.items():
        logging.getLogger(PROG).warning("%s not written: %s", name, why)
    return written


def _cmd_dicom(args) -> int:
    from .io.dicom import render_folder_frames, write_dicom

    if not (args.frame_time > 0 and math.isfinite(args.frame_time)):
        raise UsageError(f"--frame-time must be a positive number of ms, found {args.frame_time}")
    geometry, frames, scene_views = render_folder_frames(args.folder, args.channel)
    write_dicom(args.out, geometry, frames, output=args.channel, frame_time_ms=args.frame_time,
                overwrite=args.overwrite, scene_views=scene_views)
    print(f"{PROG}: wrote {len(frames)} frames of {args.channel} into {args.out}", file=sys.stderr)
    return EXIT_OK


def parse_device_option(text: str | None) -> list:
    """``--device``: None (the default rule), or one spec or several, comma-separated."""
    if text is None:
        return [None]
    specs = [part.strip() for part in text.split(",")]
    if not all(specs):
        raise UsageError(f"--device {text!r}: an empty device spec; give 'P:D' indices or part of a device name, "
                         "comma-separated for several")
    return specs


def _render_and_write(args, scene, views, outputs, previews) -> int:
    """Render on one or several devices (``--device A,B``) through compute/sweeps/local.py: the
    devices work in their own threads while this one writes each view's EXR as its chunk
    arrives, so file writing overlaps device work. The folder is checked (``--overwrite``,
    ``--resume``: compute/io/folder.py) before any device starts."""
    from .io.folder import plan_folder
    from .opencl.device import choose_device
    from .sweeps.local import render_sweep

    specs = parse_device_option(args.device)
    mode = "resume" if args.resume else "overwrite" if args.overwrite else "new"
    plan = plan_folder(args.out, scene, views, outputs, previews, mode)
    devices = specs if len(specs) > 1 else [choose_device(specs[0])]
    logging.getLogger(PROG).info("device(s): %s", ", ".join(map(str, devices)))
    on = f"on {len(devices)} devices" if len(devices) > 1 else f"on {getattr(devices[0], 'name', devices[0])}".strip()
    kept = f", {len(plan.kept)} kept from the earlier run" if plan.kept else ""
    print(
        f"{PROG}: rendering {len(plan.todo)} view(s){kept} of {args.scene} "
        f"({scene.geometry.width}x{scene.geometry.height} pixels, {len(scene.objects)} object(s)) {on}",
        file=sys.stderr,
    )
    started = time.monotonic()
    progress = Progress("rendering view")
    try:
        render_sweep(scene, devices, out_dir=plan, outputs=outputs, views=views, strategy=args.strategy,
                     previews=previews, progress=progress, return_arrays=False)
    finally:
        progress.close()
    print(f"{PROG}: rendered and wrote {args.out} in {time.monotonic() - started:.1f} s", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
