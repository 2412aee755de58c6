"""Fixtures for tests that run a real Blender binary (helpers in real_blender_env.py).

``tools/real_blender.sh test`` builds the Debian root (or finds it) and runs these tests
with ``XRAY_REAL_BLENDER=1``; without that variable they are skipped with that reason:
they are a CI step of their own, not part of ``pytest tests``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from real_blender_env import ROOT, RealBlender, Work, chroot_root, output  # noqa: E402



def pytest_collection_modifyitems(config, items):
    """Without ``XRAY_REAL_BLENDER`` every test here is skipped, saying how to run them."""
    if os.environ.get("XRAY_REAL_BLENDER"):
        return
    skip = pytest.mark.skip(reason="real-Blender tests run through tools/real_blender.sh test")
    here = Path(__file__).parent
    for item in items:
        if here in Path(item.fspath).parents:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def work() -> Work:
    base = chroot_root() / "tmp"
    host = Path(tempfile.mkdtemp(prefix="xray-real-blender-", dir=base))
    yield Work(host, f"/tmp/{host.name}")
    shutil.rmtree(host, ignore_errors=True)  # no bind mount ever lives under the root's /tmp


@pytest.fixture(scope="session")
def extension_zip(work) -> Work:
    """The linux-x64 zip, built with the root Blender's own blender_ext.py (no bpy module)."""
    dist = work / "dist"
    builder = chroot_root() / "usr/share/blender/scripts/addons_core/bl_pkg/cli/blender_ext.py"
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "build_extension.py"), "--platform", "linux-x64",
         "--output-dir", str(dist.host), "--blender-ext", str(builder)],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, output(result)
    (zip_path,) = dist.host.glob("xray_projector-*-linux_x64.zip")
    return dist / zip_path.name


@pytest.fixture(scope="session")
def blender(work, extension_zip) -> RealBlender:
    """Blender with the zip installed the way a user installs it from the command line."""
    real = RealBlender(work / "home")
    real.home.host.mkdir()
    result = real.run(["-b", "-c", "extension", "install-file", "-r", "user_default", "-e", extension_zip.inside])
    assert result.returncode == 0 and 'Installed "xray_projector"' in result.stdout, output(result)
    return real
