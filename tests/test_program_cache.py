"""The on-disk cache of compiled OpenCL programs (compute/opencl/programs.py)."""

import logging

import numpy as np
import pytest

from analytic import circular_geometry, pixel_rays, scene_dict, sphere_chord
from xray_projector.compute import load_scene
from xray_projector.compute.opencl import programs as program_cache
from xray_projector.compute.shapes.primitives import uv_sphere
from xray_projector.compute.opencl.projector import Projector


def ball_scene():
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 30.0, 24, 48)
    return load_scene(scene_dict([("ball", "m", 0, vertices, triangles)], {"m": 0.02},
                                 circular_geometry(detector=(32, 24), pixel_size=(4.0, 4.0))))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(program_cache.CACHE_ENV, str(tmp_path / "programs"))
    monkeypatch.delenv(program_cache.OFF_ENV, raising=False)
    return tmp_path / "programs"


def counted(run):
    before = dict(program_cache.counts)
    result = run()
    return result, {k: program_cache.counts[k] - before[k] for k in before}


def test_second_build_loads_the_binary_and_draws_the_same_image(cache):
    scene = ball_scene()
    first, counts = counted(lambda: Projector().render(scene)["line_integral"])
    assert counts == {"hit": 0, "miss": 1, "off": 0}
    assert len(list(cache.glob("*.bin"))) == 1
    second, counts = counted(lambda: Projector().render(scene)["line_integral"])
    assert counts == {"hit": 1, "miss": 0, "off": 0}
    np.testing.assert_array_equal(first, second)
    o, d = pixel_rays(scene.geometry.matrices[0], 32, 24)
    # a real image: within the chord error of a 24 x 48 sphere at its silhouette (0.03 of a 1.2 peak)
    assert np.max(np.abs(second[0] - 0.02 * sphere_chord(o, d, np.zeros(3), 30.0))) < 0.03


def test_other_options_are_another_entry(cache):
    counted(lambda: Projector(depth_precision="double"))
    _, counts = counted(lambda: Projector(depth_precision="float"))
    assert counts["miss"] == 1 and len(list(cache.glob("*.bin"))) == 2


def test_a_damaged_binary_is_rebuilt_with_a_warning(cache, caplog):
    scene = ball_scene()
    good = Projector().render(scene)["line_integral"]
    (entry,) = cache.glob("*.bin")
    entry.write_bytes(b"not a program binary")
    with caplog.at_level(logging.WARNING, logger="xray_projector.compute.opencl.programs"):
        again, counts = counted(lambda: Projector().render(scene)["line_integral"])
    assert counts["miss"] == 1 and "not accepted" in caplog.text
    np.testing.assert_array_equal(again, good)
    assert entry.read_bytes() != b"not a program binary"  # replaced by a good binary


def test_switched_off_writes_nothing(cache, monkeypatch):
    monkeypatch.setenv(program_cache.OFF_ENV, "1")
    _, counts = counted(lambda: Projector())
    assert counts == {"hit": 0, "miss": 0, "off": 1}
    assert not cache.exists()


def test_an_unwritable_cache_folder_only_costs_the_next_build(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv(program_cache.CACHE_ENV, str(blocker / "programs"))
    scene = ball_scene()
    image, counts = counted(lambda: Projector().render(scene)["line_integral"])
    assert counts["miss"] == 1 and image.max() > 1.0


def test_kernel_source_reads_a_path_outside_kernels_and_expands_its_includes_from_kernels(tmp_path):
    """bench/kernels/ sources go through the same loader: a path is read as it is, its
    ``#include`` of a package file is replaced by that file's text (the cache key sees it)."""
    from xray_projector.compute.opencl.device import KERNEL_DIR, kernel_source

    extra = tmp_path / "variant.cl"
    extra.write_text('#define EXTRA 1\n#include "fragments.h"\n__kernel void k(void) {}\n')
    text = kernel_source(str(extra))
    header = (KERNEL_DIR / "fragments.h").read_text()
    assert text.startswith("#define EXTRA 1\n") and text.endswith("__kernel void k(void) {}")
    assert "\n".join(header.splitlines()) in text and "#include" not in text
