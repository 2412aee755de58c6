"""blender_manifest.toml and tools/build_extension.py, without bpy or a network."""

from __future__ import annotations

import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import build_extension as be  # noqa: E402

PLATFORMS = ["linux-x64", "windows-x64", "macos-arm64", "macos-x64"]


@pytest.fixture(scope="module")
def manifest() -> dict:
    with open(ROOT / "xray_projector" / "blender_manifest.toml", "rb") as fh:
        return tomllib.load(fh)


def _blender_ext():
    path = be.find_blender_ext()
    spec = importlib.util.spec_from_file_location("blender_ext_for_tests", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_manifest_fields(manifest):
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "xray_projector"
    assert manifest["type"] == "add-on"
    assert manifest["blender_version_min"] == "4.2.13"  # 4.2.0 installs the cp313 wheels
    assert any(lic.startswith("SPDX:GPL-") for lic in manifest["license"])
    assert "files" in manifest["permissions"]
    assert manifest["platforms"] == PLATFORMS
    assert len(manifest["tagline"]) <= 64 and not manifest["tagline"].endswith((".", "!", "?"))
    import xray_projector

    assert manifest["version"] == xray_projector.__version__  # the package's version, _version.py
    # the zip is the package folder: tests, benchmarks and tools live outside it
    assert not any((ROOT / "xray_projector" / folder).exists() for folder in ("tests", "bench", "tools", "docs"))


def test_manifest_passes_blenders_own_validation(manifest):
    blender_ext = _blender_ext()
    result = blender_ext.pkg_manifest_from_dict_and_validate_all_errros(manifest, from_repo=False, strict=True)
    assert not isinstance(result, list), result


def test_wheels_cover_every_platform_and_python(manifest):
    wheels = manifest["wheels"]
    names = {be.wheel_tags(w)["name"].lower() for w in wheels}
    assert names == {"pyopencl", "pytools", "platformdirs", "typing_extensions", "siphash24", "openexr", "xraylib"}
    assert not any(be.wheel_tags(w)["name"].lower() == "numpy" for w in wheels)
    for platform in PLATFORMS:
        chosen = be.wheels_for_platform(wheels, platform)
        for package in ("pyopencl", "siphash24", "openexr", "xraylib"):
            pythons = {be.wheel_tags(w)["python"] for w in chosen if be.wheel_tags(w)["name"].lower() == package}
            assert pythons == {"cp311", "cp313"}, (platform, package, pythons)
        for package in ("pytools", "platformdirs", "typing_extensions"):
            assert any(be.wheel_tags(w)["name"].lower() == package for w in chosen), (platform, package)
        # no wheel of another platform slips in
        for w in chosen:
            assert be.blender_platforms_of_wheel(w) & {"any", platform}


def test_our_platform_rule_agrees_with_blenders(manifest):
    blender_ext = _blender_ext()
    for wheel in manifest["wheels"]:
        for platform in PLATFORMS:
            ours = platform in be.blender_platforms_of_wheel(wheel) or "any" in be.blender_platforms_of_wheel(wheel)
            theirs = blender_ext.blender_platform_compatible_with_wheel_platform_from_filepath(platform, wheel)
            assert ours == theirs, (wheel, platform)


def test_rewrite_manifest_lists():
    text = (ROOT / "xray_projector" / "blender_manifest.toml").read_text()
    one = be.rewrite_manifest_lists(text, ["linux-x64"], ["./wheels/a-1-py3-none-any.whl"])
    data = tomllib.loads(one)
    assert data["platforms"] == ["linux-x64"] and data["wheels"] == ["./wheels/a-1-py3-none-any.whl"]
    none = tomllib.loads(be.rewrite_manifest_lists(text, ["linux-x64"], None))
    assert "wheels" not in none and none["build"] == tomllib.loads(text)["build"]


def test_missing_wheels_are_reported_with_the_fix(tmp_path):
    with pytest.raises(be.BuildError, match="--download-wheels"):
        be.stage(["linux-x64"], tmp_path / "empty_cache", with_wheels=True, stage_dir=tmp_path / "stage")
