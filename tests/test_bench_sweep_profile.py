"""bench/scaling.py's exponent fit and scenes, bench/profile_sweep.py's busy union (issue 17); the command
lines of both and of bench/blas_threads.py through bench/machine.py's benchmark_arguments."""

import numpy as np
import pytest

import blas_threads
import profile_sweep
import scaling


def test_exponent_recovers_a_power_law():
    sizes = [10, 100, 1000, 10000]
    assert scaling.exponent(sizes, [3.0 * s**1.5 for s in sizes]) == pytest.approx(1.5, abs=1e-12)
    assert scaling.exponent(sizes, [7.0] * 4) == pytest.approx(0.0, abs=1e-12)
    assert scaling.exponent([5], [1.0]) is None


def test_scaling_scene_keeps_the_field_of_view_and_the_triangle_count():
    small = scaling.heart_scene(10_000, 2, (256, 256))
    large = scaling.heart_scene(40_000, 2, (512, 512))
    for scene, width in ((small, 256), (large, 512)):
        assert scene.geometry.width == width and scene.geometry.views == 2
        # the paper's detector is 640 pixels of 0.75 mm: 480 mm across at every size
        assert scene.geometry.width * scene.geometry.pixel_size[0] == pytest.approx(480.0)
    counts = [sum(len(o.mesh_at(0.0)[1]) for o in s.objects) for s in (small, large)]
    assert counts[0] == pytest.approx(10_000, rel=0.1) and counts[1] == pytest.approx(40_000, rel=0.1)


def test_busy_union_counts_overlaps_once():
    assert profile_sweep.busy_union([(0, 10), (5, 20), (30, 40), (32, 35)]) == 30
    intervals = [(int(a), int(a) + int(d)) for a, d in np.random.default_rng(1).integers(0, 100, (50, 2))]
    covered = np.zeros(300, dtype=bool)
    for start, end in intervals:
        covered[start:end] = True
    assert profile_sweep.busy_union(intervals) == int(covered.sum())


def test_device_scripts_command_lines_parse_through_the_shared_arguments(tmp_path):
    # .devrun/ and bench/device_run.sh call the benchmarks with these command lines
    profile = profile_sweep.arguments(["--scene", "mesh", "--views", "360", "--tag", "X", "--out", str(tmp_path),
                                       "--staging", "off", "--repeats", "2"])
    assert (profile.scene, profile.views, profile.tag, profile.out, profile.staging, profile.repeats) == (
        "mesh", 360, "X", str(tmp_path), "off", 2)
    assert (profile.batch, profile.device) == (8, None)
    assert profile_sweep.arguments([]).repeats == 3
    sizes = scaling.arguments(["--preset", "gpu", "--out", str(tmp_path)])
    assert (sizes.preset, sizes.out, sizes.sweeps, sizes.batch) == ("gpu", str(tmp_path), "triangles,pixels,views", 8)
    rounds = blas_threads.arguments(["--views", "12", "--rounds", "2", "--device", "cpu"])
    assert (rounds.views, rounds.rounds, rounds.device) == (12, 2, "cpu")


def test_a_benchmark_without_repeats_refuses_the_option():
    # blas_threads counts rounds, not repeats: a --repeats it would ignore is an error, not silently dropped
    with pytest.raises(SystemExit) as refused:
        blas_threads.arguments(["--repeats", "3"])
    assert refused.value.code == 2
