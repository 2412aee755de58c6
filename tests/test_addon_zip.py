"""The packaged extension: build the linux-x64 zip, install it into bpy, enable it, render.

The zip is built by tools/build_extension.py from the wheel cache (``.whl/``
or ``$XRAY_PROJECTOR_WHEEL_DIR``), never from the network: the setup step
fills the cache once with ``python tools/build_extension.py --download-wheels``.
With a complete cache the zip bundles the wheels, and the child process
imports the *bundled* pyopencl (the extension's site-packages first on
sys.path; PoCL from the virtualenv is named with ``OCL_ICD_FILENAMES``, the
bundled ICD loader finds nothing else). Without the wheels the test builds a
zip without them and the child uses the virtualenv's pyopencl.

A second child installs the same zip where no OpenCL driver exists
(``OCL_ICD_FILENAMES`` pointing nowhere) and checks the report and the log.
The CPU variant (``--with-cpu-runtime``: the same plus pocl-binary-distribution)
renders there, with the bundled PoCL that the add-on points the loader at
(addon/opencl_icd.py); it needs that wheel in the cache too
(``--download-wheels --with-cpu-runtime``).
Each child is a fresh Python process: bpy and pyopencl load once per process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import build_extension as be  # noqa: E402

CHILD = r'''
import glob, json, os, sys, tempfile
home = tempfile.mkdtemp(prefix="xray_zip_")
for kind in ("EXTENSIONS", "CONFIG", "SCRIPTS"):
    os.environ["BLENDER_USER_" + kind] = os.path.join(home, kind.lower())
import bpy
zip_path, out_dir, bundled, mode = sys.argv[1:5]
report = {}
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
report["install"] = sorted(result)
report["enabled"] = "bl_ext.user_default.xray_projector" in bpy.context.preferences.addons
site = glob.glob(os.path.join(home, "extensions", ".local", "lib", "python*", "site-packages"))
report["site_packages"] = sorted(os.listdir(site[0])) if site else []
if bundled == "1" and site:
    # prefer the bundled wheels to the virtualenv's copies
    sys.path[:] = [site[0]] + [p for p in sys.path if p != site[0]]
import pyopencl
report["pyopencl"] = pyopencl.__file__
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=0.05)
props = bpy.context.scene.xray
props.detector_width, props.detector_height, props.views = 32, 24, 2
props.pixel_size = (6.0, 6.0)
props.output_dir = out_dir
addon = sys.modules["bl_ext.user_default.xray_projector.addon.preferences"]
report["probe_error"] = addon.probe(force=True)[1]
icd = sys.modules["bl_ext.user_default.xray_projector.addon.opencl_icd"].STATE
report["opencl"] = {"uses_bundled": icd.uses_bundled, "reason": icd.reason, "bundled": str(icd.bundled)}
try:
    report["render"] = sorted(bpy.ops.xray_projector.render())
except RuntimeError as exc:
    report["render"] = ["ERROR"]
    report["message"] = str(exc)
report["files"] = sorted(os.listdir(out_dir)) if os.path.isdir(out_dir) else []
print("REPORT " + json.dumps(report))
sys.stdout.flush()
'''


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    manifest = be.read_manifest()
    wheel_dir = be.wheel_dir_from(None)
    linux_wheels = be.wheels_for_platform(manifest["wheels"], "linux-x64")
    with_wheels = not be.missing_wheels(linux_wheels, wheel_dir)
    out = tmp_path_factory.mktemp("dist")
    zips = be.build(["linux-x64"], out, wheel_dir, with_wheels, stage_dir=out / "stage")
    assert [z.name for z in zips] == [f"xray_projector-{manifest['version']}-linux_x64.zip"]
    return zips[0], with_wheels, linux_wheels


@pytest.fixture(scope="module")
def built_cpu_zips(tmp_path_factory):
    manifest = be.read_manifest()
    wheel_dir = be.wheel_dir_from(None)
    needed = be.wheels_for_platform(manifest["wheels"], "linux-x64") + [be.CPU_RUNTIME_WHEELS["linux-x64"]]
    if be.missing_wheels(needed, wheel_dir):
        pytest.skip("needs every linux-x64 wheel and pocl-binary-distribution in the wheel cache "
                    "(tools/build_extension.py --download-wheels --with-cpu-runtime)")
    out = tmp_path_factory.mktemp("dist_cpu")
    zips = be.build(["linux-x64"], out, wheel_dir, True, stage_dir=out / "stage", cpu_runtime=True)
    version = manifest["version"]
    assert [z.name for z in zips] == [f"xray_projector-{version}-linux_x64.zip", f"xray_projector-{version}-linux_x64-cpu.zip"]
    return zips[1], needed


def run_child(zip_path: Path, out_dir: Path, bundled: bool, ocl_icd: str) -> tuple[dict, str]:
    env = dict(os.environ)
    for key in list(env):
        if key.startswith(("BLENDER_USER_", "XRAY_TEST_")) or key in ("OCL_ICD_VENDORS", "XRAY_PROJECTOR_DEVICE"):
            del env[key]
    env["OCL_ICD_FILENAMES"] = ocl_icd
    env["OCL_ICD_VENDORS"] = str(out_dir.parent / "no_vendors")
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(zip_path), str(out_dir), "1" if bundled else "0", "render"],
        capture_output=True, text=True, env=env, timeout=240,
    )
    lines = [l for l in proc.stdout.splitlines() if l.startswith("REPORT ")]
    assert lines, f"child failed (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("REPORT "):]), proc.stdout + proc.stderr


def pocl_library() -> str:
    import pyopencl

    libs = sorted((Path(pyopencl.__file__).parent / ".libs").glob("libpocl*.so*"))
    if not libs:
        pytest.skip("no PoCL library beside the virtualenv's pyopencl to point the bundled loader at")
    return str(libs[0])


def test_zip_contents(built_zip):
    zip_path, with_wheels, linux_wheels = built_zip
    names = zipfile.ZipFile(zip_path).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "addon/__init__.py" in names and "compute/__init__.py" in names
    assert any(n.startswith("kernels/") for n in names)
    shipped_presets = {f"presets/xray_projector/{p.relative_to(be.PACKAGE / 'presets' / 'xray_projector').as_posix()}"
                       for p in (be.PACKAGE / "presets").rglob("*.py")}
    assert len(shipped_presets) == 4 and shipped_presets <= set(names)  # 3 geometries, 1 material set
    for excluded in ("tests/", "bench/", "tools/", "docs/", "sample_scenes/", ".whl/", ".git/", ".venv/"):
        assert not any(n.startswith(excluded) for n in names), excluded
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    wheels = sorted(n for n in names if n.startswith("wheels/"))
    if with_wheels:
        assert wheels == sorted(w[2:] for w in linux_wheels)  # linux-x64 only, cp311 and cp313
    else:
        assert wheels == []
    validate = subprocess.run(
        [sys.executable, str(be.find_blender_ext()), "validate", str(zip_path)], capture_output=True, text=True
    )
    assert validate.returncode == 0, validate.stdout + validate.stderr


def test_installed_zip_renders(built_zip, tmp_path):
    zip_path, with_wheels, _ = built_zip
    report, log = run_child(zip_path, tmp_path / "out", with_wheels, pocl_library())
    assert report["install"] == ["FINISHED"] and report["enabled"], log
    if with_wheels:
        assert {"pyopencl", "pytools", "platformdirs", "siphash24-1.9.dist-info", "openexr-3.5.3.dist-info"} <= set(report["site_packages"])
        assert "/extensions/.local/" in report["pyopencl"]  # the bundled copy did the work
    assert report["probe_error"] is None, report
    assert report["render"] == ["FINISHED"], log
    assert report["files"] == [".xray_projector_sweep.json", "geometry.json", "preview_0000.png", "preview_0001.png",
                               "view_0000.exr", "view_0001.exr"]


def test_installed_zip_without_opencl_says_so(built_zip, tmp_path):
    zip_path, with_wheels, _ = built_zip
    if not with_wheels:
        pytest.skip("needs the bundled pyopencl (fill the wheel cache: tools/build_extension.py --download-wheels)")
    report, log = run_child(zip_path, tmp_path / "out", True, str(tmp_path / "no_such_libOpenCL_driver.so"))
    assert report["enabled"]
    assert report["probe_error"].startswith("No OpenCL platform found. Install an OpenCL driver")
    assert report["render"] == ["ERROR"] and "No OpenCL platform found" in report["message"]
    assert "X-ray Projector: ERROR: No OpenCL platform found" in log  # the log names it too
    assert report["files"] == []


def test_cpu_zip_contents(built_cpu_zips):
    zip_path, needed = built_cpu_zips
    archive = zipfile.ZipFile(zip_path)
    wheels = sorted(n for n in archive.namelist() if n.startswith("wheels/"))
    assert wheels == sorted(w[2:] for w in needed)  # the plain zip's wheels plus PoCL
    manifest = archive.read("blender_manifest.toml").decode()
    assert 'platforms = [\n  "linux-x64",\n]' in manifest and "pocl_binary_distribution-3.0-" in manifest
    validate = subprocess.run(
        [sys.executable, str(be.find_blender_ext()), "validate", str(zip_path)], capture_output=True, text=True
    )
    assert validate.returncode == 0, validate.stdout + validate.stderr


def test_cpu_zip_renders_where_no_driver_exists(built_cpu_zips, tmp_path):
    zip_path, _ = built_cpu_zips
    report, log = run_child(zip_path, tmp_path / "out", True, str(tmp_path / "no_such_libOpenCL_driver.so"))
    assert report["enabled"] and "pocl_binary_distribution" in report["site_packages"], log
    assert report["opencl"]["uses_bundled"], report  # the loader was pointed at the bundled PoCL
    assert "/extensions/.local/" in report["opencl"]["bundled"]
    assert report["probe_error"] is None, report
    assert report["render"] == ["FINISHED"], log
    assert report["files"] == [".xray_projector_sweep.json", "geometry.json", "preview_0000.png", "preview_0001.png",
                               "view_0000.exr", "view_0001.exr"]
