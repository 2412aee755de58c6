"""OpenCL in the real Blender 4.3.2 (Debian 13, tools/real_blender.sh): drivers, no driver, the CPU zip.

Debian's Blender has loaded its own ICD loader (``libOpenCL.so.1``, through
ffmpeg) before any extension runs, so pyopencl's OpenCL calls reach that loader:
it reads ``OCL_ICD_VENDORS`` (a folder of .icd files) but not
``OCL_ICD_FILENAMES`` once the vendors folder is empty. An empty
``OCL_ICD_VENDORS`` folder therefore hides the root's /etc/OpenCL/vendors (Debian's
PoCL 6.0) the way a machine without any driver looks. There:

* the plain zip's ``-c xray_projector devices`` fails with the one-line message
  naming the drivers and the CPU zip, no traceback;
* the CPU zip (``tools/build_extension.py --with-cpu-runtime``, bundling
  pocl-binary-distribution) lists the bundled PoCL's CPU device and renders a
  NURBS sphere: the centre ray's line integral is 2·r·μ;
* with the system's PoCL visible, the CPU zip leaves the loader alone;
* without the system linker ``ld`` (PoCL 3.0 links every kernel with it and
  aborts the process without it; hidden here by a bind mount in a mount
  namespace of its own) the CPU zip leaves its PoCL out and says to install binutils.

Helpers from real_blender_env.py; no files are written by the renders
(``write_files=False``).
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from real_blender_env import ROOT, RealBlender, Work, chroot_root, in_root, output  # tests/real_blender, on sys.path by conftest.py

sys.path.insert(0, str(ROOT / "tools"))

import build_extension as be  # noqa: E402

from xray_projector.compute.physics.materials import material_from_spec  # noqa: E402

ADDON = "bl_ext.user_default.xray_projector"
RADIUS_MM = 50.0
# 1/mm: the default material, the soft tissue preset, as compute/physics evaluates it at 70 keV
SOFT_TISSUE_MU = float(material_from_spec("soft_tissue", {"database": "soft_tissue", "density": 1.0}).mu([70.0])[0])

# Run inside Blender: what the process has loaded, what the add-on decided, and
# (with "render") a NURBS sphere's two views, written nowhere.
INSIDE = r'''
import importlib, json, os, sys
import bpy
what = sys.argv[sys.argv.index("--") + 1]
loaded = lambda word: sorted({l.split()[-1] for l in open("/proc/self/maps") if word in l and ".so" in l})
report = {"loader_before": loaded("libOpenCL"), "vendors": os.environ.get("OCL_ICD_VENDORS")}
icd = importlib.import_module("ADDON.addon.opencl_icd").STATE
report.update(uses_bundled=icd.uses_bundled, reason=icd.reason, bundled=str(icd.bundled))
if what == "render":
    api = importlib.import_module("ADDON.addon.api")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=RADIUS_M)
    props = scene.xray
    props.detector_width, props.detector_height = 33, 25  # odd: the centre pixel is on the central ray
    props.pixel_size = (6.0, 6.0)
    result = api.render_scene(scene, views=2, write_files=False, update_images=False)
    li = result.arrays["line_integral"]
    h, w = li.shape[1:]
    report.update(shape=list(li.shape), center=[float(v[h // 2, w // 2]) for v in li], files=[str(f) for f in result.files])
report["pocl"] = loaded("libpocl")
print("XRAY_REPORT " + json.dumps(report))
'''.replace("ADDON", ADDON).replace("RADIUS_M", repr(RADIUS_MM / 1000.0))


# --------------------------------------------------------------------------- helpers


def blender(home: Work, args: list[str], env: dict | None = None) -> subprocess.CompletedProcess:
    return RealBlender(home).run(args, env=env)


def inside_report(home: Work, script: Work, what: str, env: dict | None = None) -> dict:
    result = blender(home, ["-b", "--python-exit-code", "1", "--python", script.inside, "--", what], env)
    lines = [l for l in result.stdout.splitlines() if l.startswith("XRAY_REPORT ")]
    assert result.returncode == 0 and lines, output(result)
    assert "Traceback" not in result.stdout + result.stderr, output(result)
    return json.loads(lines[-1][len("XRAY_REPORT "):])


@dataclass(frozen=True)
class Installed:
    plain: Work  # HOME with the plain linux-x64 zip installed
    cpu: Work  # HOME with the CPU zip installed
    script: Work
    empty: Work  # an empty vendors folder: no driver
    system_vendors: Work  # a copy of the root's /etc/OpenCL/vendors
    system_pocl: str  # the library Debian's pocl.icd names


@pytest.fixture(scope="module")
def installed() -> Installed:
    wheel_dir = be.wheel_dir_from(None)
    needed = be.wheels_for_platform(be.read_manifest()["wheels"], "linux-x64") + [be.CPU_RUNTIME_WHEELS["linux-x64"]]
    if be.missing_wheels(needed, wheel_dir):
        pytest.skip("needs the linux-x64 wheels and pocl-binary-distribution in the wheel cache "
                    "(tools/build_extension.py --download-wheels --with-cpu-runtime)")
    host = Path(tempfile.mkdtemp(prefix="xray-opencl-", dir=chroot_root() / "tmp"))
    work = Work(host, f"/tmp/{host.name}")
    try:
        with tempfile.TemporaryDirectory() as stage:
            plain_zip, cpu_zip = be.build(["linux-x64"], (work / "dist").host, wheel_dir, True,
                                          stage_dir=Path(stage) / "extension", cpu_runtime=True)
        assert cpu_zip.name.endswith("-linux_x64-cpu.zip")
        (work / "script.py").host.write_text(INSIDE)
        (work / "empty").host.mkdir()
        homes = {}
        for name, zip_path in (("plain", plain_zip), ("cpu", cpu_zip)):
            home = work / f"home_{name}"
            home.host.mkdir()
            result = blender(home, ["-b", "-c", "extension", "validate", f"{work.inside}/dist/{zip_path.name}"])
            assert result.returncode == 0, output(result)
            result = blender(home, ["-b", "-c", "extension", "install-file", "-r", "user_default", "-e",
                                    f"{work.inside}/dist/{zip_path.name}"])
            assert result.returncode == 0 and 'Installed "xray_projector"' in result.stdout, output(result)
            homes[name] = home
        vendors = work / "system_vendors"
        result = in_root(f"mkdir -p {vendors.inside} && cp /etc/OpenCL/vendors/*.icd {vendors.inside}/ && "
                         "cat /etc/OpenCL/vendors/pocl.icd")
        assert result.returncode == 0, output(result)
        yield Installed(homes["plain"], homes["cpu"], work / "script.py", work / "empty", vendors,
                        result.stdout.strip())
    finally:
        shutil.rmtree(host, ignore_errors=True)  # no bind mount ever lives under the root's /tmp


def devices(home: Work, env: dict | None = None) -> subprocess.CompletedProcess:
    return blender(home, ["-b", "-c", "xray_projector", "devices"], env)


def device_lines(result: subprocess.CompletedProcess) -> list[str]:
    return [l for l in result.stdout.splitlines() if l[:1].isdigit() and ":" in l.split()[0]]


# --------------------------------------------------------------------------- (a) which variable reaches pyopencl


def test_blenders_own_icd_loader_reads_OCL_ICD_VENDORS_not_OCL_ICD_FILENAMES(installed):
    report = inside_report(installed.plain, installed.script, "loaded")
    assert report["loader_before"] and all("/usr/lib/" in p for p in report["loader_before"])  # before pyopencl

    seen = devices(installed.plain, {"OCL_ICD_VENDORS": installed.system_vendors.inside})
    assert seen.returncode == 0 and any("Portable Computing Language" in l for l in device_lines(seen)), output(seen)

    hidden = devices(installed.plain, {"OCL_ICD_VENDORS": installed.empty.inside,
                                       "OCL_ICD_FILENAMES": installed.system_pocl})
    assert hidden.returncode == 1 and device_lines(hidden) == [], output(hidden)  # FILENAMES does not reach it


# --------------------------------------------------------------------------- (b, c) no driver


def test_plain_zip_without_a_driver_says_what_to_install(installed):
    result = devices(installed.plain, {"OCL_ICD_VENDORS": installed.empty.inside})
    assert result.returncode == 1 and device_lines(result) == [], output(result)
    errors = [l for l in result.stderr.splitlines() if l.startswith("xray_projector: error: ")]
    assert len(errors) == 1, output(result)
    message = errors[0][len("xray_projector: error: "):]
    assert message.startswith("No OpenCL platform found. Install an OpenCL driver: a GPU driver"), message
    assert "pocl-opencl-icd" in message and f"xray_projector-{be.read_manifest()['version']}-linux_x64-cpu.zip" in message
    assert "Traceback" not in result.stdout + result.stderr


def test_cpu_zip_without_a_driver_lists_and_renders_with_the_bundled_pocl(installed):
    env = {"OCL_ICD_VENDORS": installed.empty.inside}
    result = devices(installed.cpu, env)
    lines = device_lines(result)
    assert result.returncode == 0 and len(lines) == 1, output(result)
    assert "Portable Computing Language" in lines[0] and "CPU" in lines[0], lines

    report = inside_report(installed.cpu, installed.script, "render", env)
    assert report["uses_bundled"], report
    assert report["vendors"].endswith("/extensions/.user/user_default/xray_projector/opencl_vendors"), report
    assert report["pocl"] and all("/extensions/.local/lib/python3.13/site-packages/" in p for p in report["pocl"]), report
    assert report["shape"] == [2, 25, 33] and report["files"] == []
    assert report["center"] == pytest.approx([2 * RADIUS_MM * SOFT_TISSUE_MU] * 2, rel=1e-5)


def test_cpu_zip_leaves_a_usable_system_driver_alone(installed):
    report = inside_report(installed.cpu, installed.script, "render")
    assert not report["uses_bundled"] and report["vendors"] is None, report
    assert report["pocl"] and all(p.startswith("/usr/lib/") for p in report["pocl"]), report  # Debian's PoCL 6.0
    assert report["center"] == pytest.approx([2 * RADIUS_MM * SOFT_TISSUE_MU] * 2, rel=1e-5)


def test_cpu_zip_without_a_linker_says_to_install_binutils(installed):
    hide_ld = 'mount --bind /dev/null "$(readlink -f /usr/bin/ld)" && ! command -v ld >/dev/null && cd /tmp && '
    run = shlex.join(["blender", "-b", "-c", "xray_projector", "devices"])
    env = f"HOME={shlex.quote(installed.cpu.inside)} OCL_ICD_VENDORS={shlex.quote(installed.empty.inside)}"
    # A mount namespace inside the chroot's own (already private): the bind mount dies with it.
    result = in_root("unshare -m --propagation unchanged sh -c " + shlex.quote(f"{hide_ld}{env} {run}"))
    assert result.returncode == 1 and device_lines(result) == [], output(result)
    errors = [l for l in result.stderr.splitlines() if l.startswith("xray_projector: error: ")]
    assert len(errors) == 1 and errors[0].endswith(
        "; or install binutils (e.g. sudo apt install binutils): the bundled PoCL CPU runtime links kernels with its ld."
    ), output(result)
    assert "cpu.zip" not in errors[0] and "Traceback" not in result.stdout + result.stderr
    assert "Aborted" not in result.stdout + result.stderr
    assert os.access(chroot_root() / "usr/bin/ld", os.X_OK)  # the root's linker is untouched
