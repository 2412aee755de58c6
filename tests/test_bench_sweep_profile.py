"""bench/scaling.py's exponent fit and scenes, bench/profile_sweep.py's busy union (issue 17)."""

import numpy as np
import pytest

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
