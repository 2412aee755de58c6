"""Helpers for tests that run a real Blender binary (tools/real_blender.sh); fixtures in conftest.py.

The Blender is Debian 13's 4.3.2 (Python 3.13, numpy 2, PoCL 6.0) in a debootstrap
root, run in a chroot; ``tools/real_blender.sh test`` builds the root (or finds it)
and runs these tests with ``XRAY_REAL_BLENDER=1``. Without that variable they are
skipped with that reason: they are a separate CI step, not part of ``pytest tests``.

Paths: the root's /tmp is a folder of this machine, so a test's work folder
``Work.host`` is ``Work.inside`` within the chroot; the checkout is /repo there.
"""

from __future__ import annotations

import shlex
import subprocess
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "real_blender.sh"
IN_BLENDER = "/repo/tests/real_blender/in_blender.py"


@dataclass(frozen=True)
class Work:
    """A folder seen from both sides of the chroot."""

    host: Path
    inside: str

    def __truediv__(self, name: str) -> "Work":
        return Work(self.host / name, f"{self.inside}/{name}")


def chroot_root() -> Path:
    return Path(subprocess.run(["bash", str(SCRIPT), "root"], capture_output=True, text=True, check=True).stdout.strip())


def in_root(command: str, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run a shell command in the root (cwd /repo); ``env`` adds variables there."""
    prefix = " ".join(f"{k}={shlex.quote(str(v))}" for k, v in (env or {}).items())
    full = f"export {prefix}; {command}" if prefix else command
    return subprocess.run(["bash", str(SCRIPT), "sh", full], capture_output=True, text=True, timeout=timeout)


@dataclass(frozen=True)
class RealBlender:
    """Blender 4.3.2 in the root, with a user folder of its own (HOME) holding the extension."""

    home: Work

    def run(self, args: list[str], timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
        return in_root("blender " + shlex.join(args), timeout, dict({"HOME": self.home.inside}, **(env or {})))

    def python(self, script: str, args: list[str], blend: str | None = None, **kwargs) -> subprocess.CompletedProcess:
        head = ["-b"] + ([blend] if blend else []) + ["--python-exit-code", "1", "--python", script, "--"]
        return self.run(head + args, **kwargs)


def output(result: subprocess.CompletedProcess) -> str:
    return f"exit {result.returncode}\n--- stdout\n{result.stdout[-6000:]}\n--- stderr\n{result.stderr[-6000:]}"


