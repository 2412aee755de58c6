#!/usr/bin/env python3
"""Build the Blender extension zips: one per platform, wheels included.

    python tools/build_extension.py --download-wheels        # fill the wheel cache (network)
    python tools/build_extension.py                          # dist/xray_projector-<v>-<platform>.zip
    python tools/build_extension.py --platform linux-x64     # one platform only
    python tools/build_extension.py --no-wheels              # a zip without wheels (development)
    python tools/build_extension.py --platform linux-x64 --with-cpu-runtime
        # also dist/xray_projector-<v>-linux_x64-cpu.zip: the same plus the PoCL CPU runtime

The wheels named in ``blender_manifest.toml`` are unmodified PyPI wheels. They
are downloaded once into the wheel cache (``.whl/`` at the repository root, or
``$XRAY_PROJECTOR_WHEEL_DIR``, or ``--wheel-dir``); building never touches the
network. A build copies the source files (``git ls-files``: tracked and
untracked-but-not-ignored) into ``build/extension/``, adds the wheels under
``wheels/`` there and runs Blender's own builder, ``blender_ext.py build
--split-platforms`` (``find_blender_ext``: inside an installed ``bpy`` package or a
Debian Blender such as tools/real_blender.sh's, or ``--blender-ext PATH``; the bpy
module itself is never needed). Tests, benchmarks and tooling are excluded by the
manifest's ``[build] paths_exclude_pattern``.

``--with-cpu-runtime`` also builds a CPU variant of each chosen platform that has
one (``CPU_RUNTIME_WHEELS``: linux-x64, the only platform pocl-binary-distribution
has wheels for): ``<id>-<v>-<platform>-cpu.zip``, the same extension plus the
unmodified PyPI wheel ``pocl-binary-distribution`` (version pinned in
requirements.txt), so that a machine without any OpenCL driver still renders, on
the CPU (addon/opencl_icd.py makes the ICD loader find it). ``--download-wheels``
fetches that wheel too when ``--with-cpu-runtime`` is given.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "xray_projector"  # the extension: the package folder, its manifest inside
MANIFEST = PACKAGE / "blender_manifest.toml"
DEFAULT_WHEEL_DIR = ROOT / ".whl"
STAGE_DIR = ROOT / "build" / "extension"

# Wheel platform tag prefix -> Blender platform (enough for the wheels we ship).
_PLATFORM_RULES = (
    ("manylinux", "x86_64", "linux-x64"),
    ("linux", "x86_64", "linux-x64"),
    ("win", "amd64", "windows-x64"),
    ("macosx", "arm64", "macos-arm64"),
    ("macosx", "x86_64", "macos-x64"),
    ("macosx", "universal2", "macos-arm64"),
    ("macosx", "universal2", "macos-x64"),
)


# The PoCL CPU runtime of the CPU variants, per Blender platform (an unmodified PyPI wheel,
# its version pinned in requirements.txt). It installs libpocl and pocl.icd into pyopencl/.libs/.
CPU_RUNTIME_WHEELS = {
    "linux-x64": "./wheels/pocl_binary_distribution-3.0-py2.py3-none-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
}
CPU_SUFFIX = "-cpu"


class BuildError(Exception):
    pass


def read_manifest(path: Path = MANIFEST) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def wheel_tags(filename: str) -> dict:
    """Name, version, python, abi and platform tags of a wheel file name."""
    parts = Path(filename).name[: -len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise BuildError(f"not a wheel file name: {filename}")
    name, version = parts[0], parts[1]
    python, abi, platform = parts[-3], parts[-2], parts[-1]
    return {"name": name, "version": version, "python": python, "abi": abi, "platform": platform}


def blender_platforms_of_wheel(filename: str) -> set[str]:
    """Blender platforms a wheel installs on; ``{"any"}`` for pure wheels."""
    platforms = set()
    for tag in wheel_tags(filename)["platform"].split("."):
        if tag == "any":
            return {"any"}
        for prefix, arch, blender in _PLATFORM_RULES:
            if tag.startswith(prefix) and tag.endswith(arch):
                platforms.add(blender)
    return platforms


def wheels_for_platform(wheels: list[str], platform: str) -> list[str]:
    return [w for w in wheels if blender_platforms_of_wheel(w) & {"any", platform}]


def wheel_dir_from(arg: str | None) -> Path:
    if arg:
        return Path(arg).resolve()
    env = os.environ.get("XRAY_PROJECTOR_WHEEL_DIR")
    return Path(env).resolve() if env else DEFAULT_WHEEL_DIR


def download_wheels(wheels: list[str], wheel_dir: Path, python: str = sys.executable) -> list[Path]:
    """Fetch every listed wheel missing from ``wheel_dir`` with ``pip download``."""
    wheel_dir.mkdir(parents=True, exist_ok=True)
    fetched = []
    for wheel in wheels:
        filename = Path(wheel).name
        target = wheel_dir / filename
        if target.exists():
            continue
        tags = wheel_tags(filename)
        command = [
            python, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
            "--dest", str(wheel_dir), f"{tags['name']}=={tags['version']}",
        ]
        if tags["platform"] != "any":
            for platform in tags["platform"].split("."):
                command += ["--platform", platform]
            python_tag = next((p for p in tags["python"].split(".") if p[2:3] == "3"), tags["python"])  # py2.py3 -> py3
            command += ["--python-version", python_tag[2:], "--implementation", python_tag[:2], "--abi", tags["abi"]]
        print("downloading", filename, flush=True)
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            raise BuildError(f"pip download failed for {filename}:\n{result.stderr.strip()}")
        if not target.exists():
            got = sorted(p.name for p in wheel_dir.glob(f"{tags['name']}-{tags['version']}-*.whl"))
            raise BuildError(
                f"pip download did not produce {filename} (found {', '.join(got) or 'nothing'}); "
                "update the wheel list in blender_manifest.toml"
            )
        fetched.append(target)
    return fetched


def missing_wheels(wheels: list[str], wheel_dir: Path) -> list[str]:
    return [w for w in wheels if not (wheel_dir / Path(w).name).exists()]


BLENDER_EXT = "scripts/addons_core/bl_pkg/cli/blender_ext.py"  # inside a Blender's data folder
# Debian's Blender, as tools/real_blender.sh installs it in its root (or a system-wide install).
REAL_BLENDER_ROOT = Path(os.environ.get("XRAY_REAL_BLENDER_ROOT", "/var/cache/xray-projector/trixie-blender"))
SYSTEM_BLENDER_EXT = ("usr/share/blender/" + BLENDER_EXT,)


def find_blender_ext(arg: str | None = None) -> Path:
    """Blender's extension builder (a standalone script): ``--blender-ext``, else the copy
    inside an installed ``bpy`` package, else a Debian Blender's (the real-Blender root of
    tools/real_blender.sh, or /). Building never needs the bpy module itself."""
    if arg:
        path = Path(arg)
        if not path.is_file():
            raise BuildError(f"--blender-ext {arg}: no such file")
        return path
    spec = importlib.util.find_spec("bpy")
    for location in (spec.submodule_search_locations or []) if spec else []:
        found = sorted(Path(location).glob(f"*/{BLENDER_EXT}"))
        if found:
            return found[-1]
    for root in (REAL_BLENDER_ROOT, Path("/")):
        for relative in SYSTEM_BLENDER_EXT:
            if (root / relative).is_file():
                return root / relative
    raise BuildError(
        "cannot find Blender's extension builder blender_ext.py: run tools/real_blender.sh setup, "
        f"install bpy, or pass --blender-ext .../{BLENDER_EXT}"
    )


def source_files(root: Path = PACKAGE) -> list[Path]:
    """Files of the package folder to stage: git's view (tracked plus untracked, not ignored),
    else a walk."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=root, capture_output=True, check=True,
        ).stdout.decode()
        files = [root / f for f in out.split("\0") if f]
    except (OSError, subprocess.CalledProcessError):
        skip = {"__pycache__"}
        files = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if d not in skip]
            files += [Path(dirpath) / f for f in filenames]
    return [f for f in files if f.is_file()]


def _toml_list(name: str, items: list[str]) -> str:
    body = "".join(f'  "{item}",\n' for item in items)
    return f"{name} = [\n{body}]" if items else f"{name} = []"


def rewrite_manifest_lists(text: str, platforms: list[str], wheels: list[str] | None) -> str:
    """The manifest text with its ``platforms`` and ``wheels`` arrays replaced."""
    text = re.sub(r"(?ms)^platforms\s*=\s*\[.*?\]", lambda m: _toml_list("platforms", platforms), text, count=1)
    if wheels is None or not wheels:
        text = re.sub(r"(?ms)^wheels\s*=\s*\[.*?\]\n?", "", text, count=1)
    else:
        text = re.sub(r"(?ms)^wheels\s*=\s*\[.*?\]", lambda m: _toml_list("wheels", wheels), text, count=1)
    return text


def stage(platforms: list[str], wheel_dir: Path, with_wheels: bool, stage_dir: Path = STAGE_DIR,
          extra_wheels: list[str] = ()) -> Path:
    """Copy the sources and the needed wheels (plus ``extra_wheels``) into ``stage_dir``."""
    manifest = read_manifest()
    all_platforms = manifest.get("platforms", [])
    unknown = sorted(set(platforms) - set(all_platforms))
    if unknown:
        raise BuildError(f"unknown platform(s) {', '.join(unknown)} (manifest lists {', '.join(all_platforms)})")
    wheels = sorted({w for p in platforms for w in wheels_for_platform(manifest.get("wheels", []), p)},
                    key=manifest.get("wheels", []).index) if with_wheels else []
    wheels += [w for w in extra_wheels if w not in wheels]
    missing = missing_wheels(wheels, wheel_dir)
    if missing:
        extra = " --with-cpu-runtime" if set(missing) & set(extra_wheels) else ""
        raise BuildError(
            f"{len(missing)} wheel(s) missing from {wheel_dir}, e.g. {Path(missing[0]).name}; "
            f"run: python tools/build_extension.py --download-wheels{extra}"
        )
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True)
    for src in source_files():
        rel = src.relative_to(PACKAGE)
        if rel.parts[0] == "wheels" or rel.name == "blender_manifest.toml" and len(rel.parts) == 1:
            continue
        dst = stage_dir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    if wheels:
        (stage_dir / "wheels").mkdir()
        for wheel in wheels:
            shutil.copy2(wheel_dir / Path(wheel).name, stage_dir / "wheels" / Path(wheel).name)
    text = MANIFEST.read_text(encoding="utf-8")
    (stage_dir / "blender_manifest.toml").write_text(
        rewrite_manifest_lists(text, platforms, wheels if with_wheels else None), encoding="utf-8"
    )
    return stage_dir


def cpu_zip_name(manifest: dict, platform: str) -> str:
    """``<id>-<version>-<platform>-cpu.zip`` (compute.opencl.device.cpu_zip_name names it to users)."""
    return f"{manifest['id']}-{manifest['version']}-{platform.replace('-', '_')}{CPU_SUFFIX}.zip"


def cpu_runtime_platforms(platforms: list[str] | None, explicit: bool) -> list[str]:
    """The chosen platforms that get a CPU variant; naming one without a CPU runtime wheel is an error."""
    missing = [p for p in platforms if p not in CPU_RUNTIME_WHEELS]
    if explicit and missing:
        raise BuildError(
            f"no CPU runtime for {', '.join(missing)}: pocl-binary-distribution has wheels for "
            f"{', '.join(CPU_RUNTIME_WHEELS)} only"
        )
    return [p for p in platforms if p in CPU_RUNTIME_WHEELS]


def build_cpu_variant(
    platform: str,
    output_dir: Path = ROOT / "dist",
    wheel_dir: Path = DEFAULT_WHEEL_DIR,
    blender_ext: str | None = None,
    stage_dir: Path = STAGE_DIR.with_name("extension-cpu"),
) -> Path:
    """The zip of ``platform`` with the PoCL CPU runtime wheel added; return its path."""
    if platform not in CPU_RUNTIME_WHEELS:
        raise BuildError(f"no CPU runtime wheel for {platform} (only {', '.join(CPU_RUNTIME_WHEELS)})")
    manifest = read_manifest()
    builder = find_blender_ext(blender_ext)
    staged = stage([platform], wheel_dir, True, stage_dir, extra_wheels=[CPU_RUNTIME_WHEELS[platform]])
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    path = output_dir / cpu_zip_name(manifest, platform)
    # One platform, so no --split-platforms: the builder writes exactly this file name.
    command = [sys.executable, str(builder), "build", "--source-dir", str(staged), "--output-filepath", str(path)]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise BuildError(f"blender_ext.py build failed:\n{result.stdout}{result.stderr}")
    if not path.exists():
        raise BuildError(f"the builder did not write {path}:\n{result.stdout}")
    return path


def build(
    platforms: list[str] | None = None,
    output_dir: Path = ROOT / "dist",
    wheel_dir: Path = DEFAULT_WHEEL_DIR,
    with_wheels: bool = True,
    blender_ext: str | None = None,
    stage_dir: Path = STAGE_DIR,
    cpu_runtime: bool = False,
) -> list[Path]:
    """Build one zip per platform into ``output_dir`` (with ``cpu_runtime``, also the CPU
    variants, ``cpu_runtime_platforms``); return their paths."""
    manifest = read_manifest()
    explicit = bool(platforms)
    platforms = list(platforms or manifest["platforms"])
    cpu_platforms = cpu_runtime_platforms(platforms, explicit) if cpu_runtime else []
    if cpu_platforms and not with_wheels:
        raise BuildError("--with-cpu-runtime needs the wheels (drop --no-wheels)")
    builder = find_blender_ext(blender_ext)
    staged = stage(platforms, wheel_dir, with_wheels, stage_dir)
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    command = [
        sys.executable, str(builder), "build",
        "--source-dir", str(staged), "--output-dir", str(output_dir), "--split-platforms",
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise BuildError(f"blender_ext.py build failed:\n{result.stdout}{result.stderr}")
    zips = [
        output_dir / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip" for p in platforms
    ]
    for path in zips:
        if not path.exists():
            raise BuildError(f"the builder did not write {path}:\n{result.stdout}")
    for platform in cpu_platforms:
        zips.append(build_cpu_variant(platform, output_dir, wheel_dir, blender_ext,
                                      stage_dir.with_name(stage_dir.name + CPU_SUFFIX)))
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--download-wheels", action="store_true", help="fetch missing wheels into the cache (network)")
    parser.add_argument("--download-only", action="store_true", help="fetch wheels, build nothing")
    parser.add_argument("--wheel-dir", help="wheel cache (default: $XRAY_PROJECTOR_WHEEL_DIR or .whl/)")
    parser.add_argument("--platform", action="append", help="build only this platform (repeatable)")
    parser.add_argument("--output-dir", default=str(ROOT / "dist"), help="where the zips go (default dist/)")
    parser.add_argument("--no-wheels", action="store_true", help="leave the wheels out (development zip)")
    parser.add_argument("--blender-ext", help="path to blender_ext.py (default: found by find_blender_ext)")
    parser.add_argument(
        "--with-cpu-runtime", action="store_true",
        help="also build <id>-<v>-<platform>-cpu.zip, bundling the PoCL CPU runtime (linux-x64 only)",
    )
    args = parser.parse_args(argv)

    wheel_dir = wheel_dir_from(args.wheel_dir)
    try:
        if args.download_wheels or args.download_only:
            wanted = read_manifest().get("wheels", [])
            if args.with_cpu_runtime:
                wanted += [CPU_RUNTIME_WHEELS[p] for p in cpu_runtime_platforms(
                    args.platform or list(CPU_RUNTIME_WHEELS), bool(args.platform))]
            fetched = download_wheels(wanted, wheel_dir)
            print(f"wheel cache {wheel_dir}: {len(fetched)} downloaded, all {len(wanted)} present")
            if args.download_only:
                return 0
        zips = build(args.platform, Path(args.output_dir), wheel_dir, not args.no_wheels, args.blender_ext,
                     cpu_runtime=args.with_cpu_runtime)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for path in zips:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
