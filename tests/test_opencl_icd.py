"""The bundled-PoCL fallback of the CPU zip (addon/opencl_icd.py) and the one no-OpenCL message.

Plain Python, no bpy: the .icd file, which ICD loader a probe uses, when the
bundled PoCL replaces the vendors folder (a fake probe), and the real probe with
this virtualenv's pyopencl and pocl-binary-distribution (pyopencl's own ICD
loader; the real Blender's Debian loader is tests/real_blender/test_opencl_fallback.py).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from xray_projector.addon import opencl_icd
from xray_projector.compute.opencl import device

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import build_extension as be  # noqa: E402

FP64 = "cl_khr_byte_addressable_store cl_khr_fp64 cl_khr_int64_base_atomics"


def fake_pyopencl(tmp_path: Path, pocl: bool = True, loader: bool = True) -> Path:
    libs = tmp_path / "site" / "pyopencl" / ".libs"
    libs.mkdir(parents=True)
    if pocl:
        (libs / "libpocl-0123abcd.so").write_bytes(b"")
        (libs / "pocl.icd").write_text("libpocl-0123abcd.so")
    if loader:
        (libs / "libOpenCL-a5a9c2e2.so.1.0.0").write_bytes(b"")
    return libs.parent


def maps_file(tmp_path: Path, *paths: str) -> str:
    lines = ["7f0000000000-7f0000001000 r-xp 00000000 00:00 0 [vdso]"]
    lines += [f"7f00000{k:05x}000-7f00000{k:05x}800 r-xp 00000000 08:01 {k} {p}" for k, p in enumerate(paths)]
    lines.append("7f0000002000-7f0000003000 rw-p 00000000 00:00 0")  # anonymous: five fields
    path = tmp_path / "maps"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def linker_path(tmp_path: Path) -> str:
    """A PATH folder holding an executable ``ld`` (PoCL links kernels with the system's)."""
    folder = tmp_path / "bin"
    folder.mkdir(exist_ok=True)
    (folder / "ld").write_text("#!/bin/sh\n")
    (folder / "ld").chmod(0o755)
    return str(folder)


class FakeProbe:
    def __init__(self, result=(), error: Exception | None = None):
        self.result, self.error, self.calls = list(result), error, []

    def __call__(self, loader, env):
        self.calls.append((loader, dict(env)))
        if self.error:
            raise self.error
        return self.result


def one_device(extensions: str, name: str = "Some GPU") -> list[dict]:
    return [{"platform": "Vendor", "devices": [{"name": name, "type": 4, "extensions": extensions}]}]


# --------------------------------------------------------------------------- the .icd file


def test_write_icd_names_the_library_by_absolute_path_alone(tmp_path):
    library = tmp_path / "lib" / "libpocl-1.so"
    library.parent.mkdir()
    library.write_bytes(b"")
    folder = tmp_path / "vendors"
    folder.mkdir()
    (folder / "old.icd").write_text("/somewhere/else.so\n")
    (folder / "notes.txt").write_text("kept")
    icd = opencl_icd.write_icd(folder, library)
    assert icd == folder / opencl_icd.ICD_NAME
    assert icd.read_text() == f"{library.resolve()}\n"
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt", opencl_icd.ICD_NAME]  # the loader sees it alone
    stamp = icd.stat().st_mtime_ns
    os.utime(icd, ns=(stamp - 10**9, stamp - 10**9))
    opencl_icd.write_icd(folder, library)  # same text: not rewritten
    assert icd.stat().st_mtime_ns == stamp - 10**9
    other = tmp_path / "lib" / "libpocl-2.so"
    opencl_icd.write_icd(folder, other)  # another library: rewritten
    assert icd.read_text() == f"{other.resolve()}\n"


def test_write_icd_creates_the_folder(tmp_path):
    icd = opencl_icd.write_icd(tmp_path / "a" / "b", tmp_path / "libpocl.so")
    assert icd.read_text().strip() == str((tmp_path / "libpocl.so").resolve())


# --------------------------------------------------------------------------- finding things


def test_bundled_pocl_is_the_library_beside_pyopencl(tmp_path):
    pyopencl_dir = fake_pyopencl(tmp_path)
    assert opencl_icd.bundled_pocl(pyopencl_dir) == (pyopencl_dir / ".libs" / "libpocl-0123abcd.so").resolve()
    assert opencl_icd.bundled_pocl(fake_pyopencl(tmp_path / "plain", pocl=False)) is None
    assert opencl_icd.bundled_pocl(tmp_path / "missing") is None


def test_a_loader_already_in_the_process_wins_over_pyopencls_own(tmp_path):
    pyopencl_dir = fake_pyopencl(tmp_path)
    own = str(pyopencl_dir / ".libs" / "libOpenCL-a5a9c2e2.so.1.0.0")
    system = "/usr/lib/x86_64-linux-gnu/libOpenCL.so.1.0.0"
    maps = maps_file(tmp_path, "/usr/bin/blender", own, system, "/usr/lib/x86_64-linux-gnu/libavutil.so.59")
    assert opencl_icd.loaded_icd_loader(maps) == system
    assert opencl_icd.icd_loader(pyopencl_dir, maps) == (system, {})

    maps = maps_file(tmp_path, "/usr/bin/python3", own)  # pyopencl's own loader is no foreign one
    assert opencl_icd.loaded_icd_loader(maps) is None
    path, extra = opencl_icd.icd_loader(pyopencl_dir, maps)
    assert path == own
    assert extra["PYOPENCL_HOME"] == str(pyopencl_dir)  # as pyopencl sets it
    assert extra["LD_LIBRARY_PATH"].split(":")[0] == str(pyopencl_dir / ".libs")  # pocl.icd's bare name resolves
    assert opencl_icd.icd_loader(fake_pyopencl(tmp_path / "x", loader=False), maps) == ("libOpenCL.so.1", {})
    assert opencl_icd.loaded_icd_loader(str(tmp_path / "no_maps")) is None


# --------------------------------------------------------------------------- when the bundled PoCL is used


def test_a_usable_device_leaves_the_loader_alone(tmp_path):
    env = {"OCL_ICD_VENDORS": "/etc/OpenCL/vendors", "PATH": linker_path(tmp_path)}
    probe = FakeProbe(one_device(FP64, "Big GPU"))
    folder_calls = []
    outcome = opencl_icd.setup(lambda: folder_calls.append(1) or tmp_path / "v", env, bundled=tmp_path / "libpocl.so",
                               loader=("/usr/lib/libOpenCL.so.1", {}), probe=probe, platform="linux")
    assert not outcome.uses_bundled and outcome.system_devices == ["Big GPU"]
    assert env == {"OCL_ICD_VENDORS": "/etc/OpenCL/vendors", "PATH": linker_path(tmp_path)}
    assert folder_calls == []  # nothing written
    assert probe.calls == [("/usr/lib/libOpenCL.so.1", env)]  # probed with the environment as it is
    assert opencl_icd.STATE is outcome


@pytest.mark.parametrize("probe", [
    FakeProbe([]),  # no platform at all
    FakeProbe(one_device("cl_khr_byte_addressable_store cl_khr_int64_base_atomics")),  # no double precision
    FakeProbe([{"platform": "Empty", "devices": []}]),  # a platform without devices
    FakeProbe(error=RuntimeError("the OpenCL probe failed (exit -11): Segmentation fault")),  # a crashing driver
], ids=["no-platform", "no-fp64", "no-devices", "probe-fails"])
def test_no_usable_device_points_the_loader_at_the_bundled_pocl(tmp_path, probe):
    library = tmp_path / "site" / "pyopencl" / ".libs" / "libpocl-0123abcd.so"
    env = {"OCL_ICD_VENDORS": str(tmp_path / "empty"), "HOME": "/home/u", "PATH": linker_path(tmp_path)}
    outcome = opencl_icd.setup(tmp_path / "vendors", env, bundled=library, loader=("/usr/lib/libOpenCL.so.1", {}),
                               probe=probe, platform="linux")
    assert outcome.uses_bundled and outcome.system_devices == []
    assert env["OCL_ICD_VENDORS"] == str(tmp_path / "vendors") and env["HOME"] == "/home/u"
    assert outcome.linker == str(Path(linker_path(tmp_path)) / "ld")
    assert (tmp_path / "vendors" / opencl_icd.ICD_NAME).read_text() == f"{library.resolve()}\n"
    assert (outcome.probe_error is not None) == (probe.error is not None)
    assert "no usable OpenCL device" in outcome.reason

    # Registering again (the add-on disabled and enabled) keeps it without probing: the
    # loader of this process may have read the folder already.
    again = FakeProbe(one_device(FP64))
    outcome = opencl_icd.setup(tmp_path / "elsewhere", env, bundled=library, loader=("/usr/lib/libOpenCL.so.1", {}),
                               probe=again, platform="linux")
    assert outcome.uses_bundled and again.calls == [] and env["OCL_ICD_VENDORS"] == str(tmp_path / "vendors")


def test_without_a_python_to_probe_with_the_vendors_folder_decides(tmp_path):
    library = tmp_path / "libpocl.so"
    vendors = tmp_path / "vendors_with_driver"
    vendors.mkdir()
    (vendors / "nvidia.icd").write_text("libnvidia-opencl.so.1\n")
    unavailable = FakeProbe(error=opencl_icd.ProbeUnavailable("cannot run the OpenCL probe with /x/python3"))
    env = {"OCL_ICD_VENDORS": str(vendors)}
    outcome = opencl_icd.setup(tmp_path / "v", env, bundled=library, loader=("l", {}), probe=unavailable, platform="linux")
    assert not outcome.uses_bundled and "nvidia.icd" in outcome.reason and env == {"OCL_ICD_VENDORS": str(vendors)}
    env = {"OCL_ICD_VENDORS": str(tmp_path / "no_vendors"), "PATH": linker_path(tmp_path)}  # nothing listed: the bundled PoCL
    outcome = opencl_icd.setup(tmp_path / "v", env, bundled=library, loader=("l", {}), probe=unavailable, platform="linux")
    assert outcome.uses_bundled and env["OCL_ICD_VENDORS"] == str(tmp_path / "v")
    with pytest.raises(opencl_icd.ProbeUnavailable):
        opencl_icd.probe_devices("libOpenCL.so.1", {}, python=str(tmp_path / "no_python"))


def test_without_a_linker_the_bundled_pocl_is_left_out(tmp_path, caplog):
    """PoCL 3.0 links every kernel with the system's ld and aborts the process without it."""
    (tmp_path / "nobin").mkdir()
    env = {"OCL_ICD_VENDORS": str(tmp_path / "empty"), "PATH": str(tmp_path / "nobin")}
    with caplog.at_level("WARNING"):
        outcome = opencl_icd.setup(tmp_path / "v", env, bundled=tmp_path / "libpocl.so", loader=("l", {}),
                                   probe=FakeProbe([]), platform="linux")
    assert not outcome.uses_bundled and outcome.linker is None and "no linker ld" in outcome.reason
    assert env["OCL_ICD_VENDORS"] == str(tmp_path / "empty") and not (tmp_path / "v").exists()
    assert any("needs the system linker ld" in r.getMessage() for r in caplog.records)


def test_the_probe_sees_what_pyopencls_own_loader_will_see(tmp_path):
    pyopencl_dir = fake_pyopencl(tmp_path)
    env = {"PATH": "/usr/bin"}
    probe = FakeProbe(one_device(FP64))
    loader = opencl_icd.icd_loader(pyopencl_dir, maps_file(tmp_path, "/usr/bin/python3"))
    opencl_icd.setup(tmp_path / "v", env, bundled=opencl_icd.bundled_pocl(pyopencl_dir), loader=loader,
                     probe=probe, platform="linux")
    (path, seen), = probe.calls
    assert path.endswith("libOpenCL-a5a9c2e2.so.1.0.0") and seen["PYOPENCL_HOME"] == str(pyopencl_dir)
    assert env == {"PATH": "/usr/bin"}  # the extra variables are the child's only


def test_nothing_is_probed_without_a_bundled_pocl_or_off_linux(tmp_path):
    probe = FakeProbe(error=AssertionError("must not probe"))
    env: dict = {}
    for kwargs in ({"bundled": None, "platform": "linux"}, {"bundled": tmp_path / "libpocl.so", "platform": "win32"},
                   {"bundled": tmp_path / "libpocl.so", "platform": "darwin"}):
        outcome = opencl_icd.setup(tmp_path / "v", env, loader=("x", {}), probe=probe, **kwargs)
        assert not outcome.uses_bundled
    assert env == {} and probe.calls == [] and not (tmp_path / "v").exists()


def test_usable_devices_apply_the_device_rules_fp64_test():
    platforms = one_device(FP64, "A") + one_device("cl_khr_icd", "B") + [{"platform": "P", "devices": []}]
    assert opencl_icd.usable_devices(platforms) == ["A"]
    assert device.has_fp64(FP64) and not device.has_fp64("cl_khr_icd")


# --------------------------------------------------------------------------- the real probe (pyopencl's own loader)


def venv_pocl() -> tuple[Path, Path]:
    import importlib.util

    spec = importlib.util.find_spec("pyopencl")
    pyopencl_dir = Path(spec.origin).parent
    library = opencl_icd.bundled_pocl(pyopencl_dir)
    if library is None:
        pytest.skip("pocl-binary-distribution is not installed beside pyopencl")
    return pyopencl_dir, library


def test_real_probe_with_pyopencls_loader(tmp_path):
    pyopencl_dir, _ = venv_pocl()
    path, extra = opencl_icd.icd_loader(pyopencl_dir, maps_file(tmp_path, "/usr/bin/python3"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCL_ICD")}
    found = opencl_icd.probe_devices(path, dict(env, **extra))
    assert any("Portable Computing Language" in p["platform"] for p in found), found  # via PYOPENCL_HOME
    assert opencl_icd.usable_devices(found)
    # A missing vendors folder (the loader takes it for a library name) hides even that PoCL.
    assert opencl_icd.probe_devices(path, dict(env, OCL_ICD_VENDORS=str(tmp_path / "no_vendors"), **extra)) == []
    with pytest.raises(RuntimeError, match="probe failed"):
        opencl_icd.probe_devices(str(tmp_path / "libOpenCL_missing.so.1"), env)
    with pytest.raises(RuntimeError, match="did not finish"):
        opencl_icd.probe_devices(path, dict(env, **extra), timeout=0.001)


def test_fallback_end_to_end_with_pyopencls_loader(tmp_path):
    """A missing OCL_ICD_VENDORS folder hides even the PoCL beside pyopencl; the fallback brings it back."""
    pyopencl_dir, library = venv_pocl()
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCL_ICD")}
    env["OCL_ICD_VENDORS"] = str(tmp_path / "no_vendors")
    loader = opencl_icd.icd_loader(pyopencl_dir, maps_file(tmp_path, "/usr/bin/python3"))
    outcome = opencl_icd.setup(tmp_path / "vendors", env, bundled=library, loader=loader, platform="linux")
    assert outcome.uses_bundled and outcome.probe_error is None
    assert env["OCL_ICD_VENDORS"] == str(tmp_path / "vendors")
    code = "import pyopencl as cl; print(sorted({p.name for p in cl.get_platforms()}))"
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "Portable Computing Language" in result.stdout


# --------------------------------------------------------------------------- the one no-OpenCL message


def test_one_install_hint_for_the_command_line_and_blender(monkeypatch):
    from xray_projector.compute import cli

    assert cli.INSTALL_HINT is device.INSTALL_HINT
    text = device.install_hint()
    assert text.startswith("no OpenCL platform found. ") and "pip install pocl-binary-distribution" in text
    monkeypatch.setattr(device, "_this_platform", lambda: "linux-x64")
    blender = device.install_hint(blender=True)
    assert blender.startswith("No OpenCL platform found. Install an OpenCL driver: a GPU driver with an OpenCL ICD")
    assert "xray_projector-0.1.0-linux_x64-cpu.zip" in blender and "pip" not in blender
    installed = device.install_hint(blender=True, cpu_zip="installed")  # the CPU zip is there already
    assert installed.startswith("No OpenCL platform found. Install an OpenCL driver") and "cpu.zip" not in installed
    linker = device.install_hint(blender=True, cpu_zip="needs-linker")  # ... but the system has no ld
    assert "cpu.zip" not in linker and linker.endswith("; or install binutils (e.g. sudo apt install binutils): "
                                                       "the bundled PoCL CPU runtime links kernels with its ld")
    monkeypatch.setattr(device, "_this_platform", lambda: None)  # Windows, macOS: no CPU zip to offer
    assert "cpu.zip" not in device.install_hint(blender=True) and "Intel's CPU Runtime" in device.install_hint(blender=True)
    for message in (text, blender, installed, linker):
        assert "\n" not in message and not message.endswith(".")


def test_the_driver_list_is_written_once():
    """addon/ and compute/ take the message from compute.opencl.device; no second copy of it."""
    package = ROOT / "xray_projector"
    copies = [p.relative_to(package).as_posix() for folder in ("addon", "compute") for p in (package / folder).rglob("*.py")
              if re.search(r"pocl-opencl-icd|Intel's CPU Runtime", p.read_text(encoding="utf-8"))]
    assert copies == ["compute/opencl/device.py"]


def test_the_cpu_zip_named_to_users_is_the_one_the_build_makes():
    manifest = be.read_manifest()
    assert device.cpu_zip_name() == be.cpu_zip_name(manifest, "linux-x64") == "xray_projector-0.1.0-linux_x64-cpu.zip"
    assert set(be.CPU_RUNTIME_WHEELS) == set(device.CPU_ZIP_PLATFORMS)


def test_the_cpu_runtime_wheel_is_the_pinned_version():
    pins = dict(line.strip().split("==") for line in (ROOT / "requirements.txt").read_text().splitlines() if "==" in line)
    for wheel in be.CPU_RUNTIME_WHEELS.values():
        tags = be.wheel_tags(Path(wheel).name)
        assert tags["name"] == "pocl_binary_distribution" and tags["version"] == pins["pocl-binary-distribution"]
        assert be.blender_platforms_of_wheel(wheel) == {"linux-x64"}
    with pytest.raises(be.BuildError, match="no CPU runtime for windows-x64"):
        be.cpu_runtime_platforms(["linux-x64", "windows-x64"], explicit=True)
    assert be.cpu_runtime_platforms(["linux-x64", "windows-x64", "macos-arm64"], explicit=False) == ["linux-x64"]
